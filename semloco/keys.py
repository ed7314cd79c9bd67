"""TensorDict key names shared by the env, the transforms, the rewards and the analysis.

Import these instead of retyping strings. Shapes are per batch of ``N`` envs; frames as in
:mod:`semloco.geometry` (world z-up, body = base link, heading = world rotated by base yaw).
"""

# ---- raw state written by semloco.envs.Go2Env ------------------------------------------------
BASE_POS = "base_pos"                  # [N, 3] world (m)
BASE_QUAT = "base_quat"                # [N, 4] world, (w, x, y, z)
BASE_POSE = "base_pose"                # [N, 3] world planar pose (x, y, yaw)
BASE_LIN_VEL = "base_lin_vel"          # [N, 3] body frame (m/s)
BASE_ANG_VEL = "base_ang_vel"          # [N, 3] body frame (rad/s)
PROJECTED_GRAVITY = "projected_gravity"  # [N, 3] body frame, unit
JOINT_POS = "joint_pos"                # [N, 12] (rad), order of semloco.robot.JOINT_NAMES
JOINT_VEL = "joint_vel"                # [N, 12] (rad/s)
JOINT_TORQUE = "joint_torque"          # [N, 12] applied actuator torque (N·m)
JOINT_TARGET = "joint_target"          # [N, 12] PD position target of the last action (rad)
FOOT_POS = "foot_pos"                  # [N, 4, 3] world, foot sphere centres (m)
FOOT_VEL = "foot_vel"                  # [N, 4, 3] world (m/s)
FOOT_CONTACT = "foot_contact"          # [N, 4] bool, foot touches the floor (end of step)
FOOT_OBSTACLE_CONTACT = "foot_obstacle_contact"  # [N, 4] bool, foot touched an obstacle this step
BODY_CONTACT = "body_contact"          # [N, 13] bool, non-foot part touched anything this step
                                       #   order semloco.robot.BODY_CONTACT_PARTS
OBSTACLE_AABB = "obstacle_aabb"        # [N, K, 4] world (x_min, y_min, x_max, y_max) (m)
OBSTACLE_HEIGHT = "obstacle_height"    # [N, K] top height above the floor (m)
OBSTACLE_COST = "obstacle_cost"        # [N, K] fragility in [0, 1]
OBSTACLE_LABEL = "obstacle_label"      # [N, K] long, semantic class (semloco.envs.catalogue)
OBSTACLE_VALID = "obstacle_valid"      # [N, K] bool, slot holds an obstacle
DENSITY = "obstacle_density"           # [N, 1] obstacles per m² of the current layout
STEP_COUNT = "step_count"              # [N, 1] long, policy steps since reset

# ---- written by transforms --------------------------------------------------------------------
COMMAND = "command"                    # [N, 3] (v_x, v_y, omega_z) heading frame (m/s, rad/s)
BEHAVIOUR = "behaviour"                # [N, 13] B_t of DESIGN.md
GAIT_PHASE = "gait_phase"              # [N, 1] in [0, 1)
FOOT_PHASE = "foot_phase"              # [N, 4] in [0, 1)
FOOT_SWING = "foot_swing"              # [N, 4] bool, scheduled swing
SWING_PROGRESS = "swing_progress"      # [N, 4] phi_swing in [0, 1] (0 in stance)
FOOT_TARGET = "foot_target"            # [N, 4, 2] planned foothold, heading frame (m)
FOOT_TARGET_WORLD = "foot_target_world"  # [N, 4, 2] planned foothold, world (m)
FOOT_TARGET_SAFE = "foot_target_safe"  # [N, 4] bool, a collision-free candidate existed
FOOT_RAIBERT_WORLD = "foot_raibert_world"  # [N, 4, 2] the target's Raibert point, world (m)
MAPS = "maps"                          # [N, 2, 30, 24] (elevation, semantic) as the policy sees them
MAPS_TRUE = "maps_true"                # [N, 2, 30, 24] ground truth (privileged critic)
MAP_POSE = "map_pose"                  # [N, 3] world pose whose heading frame the shown maps are in
