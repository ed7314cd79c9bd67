<!--
  Unitree Go2, written for semloco from the published figures (shared/go2/figures.md):
  kinematic tree, joint ranges, masses and inertias, torque limits. Collision geometry is
  primitives only. Joint order FL, FR, RL, RR x (hip, thigh, calf) — the same order as
  semloco/robot.py, which the tests check against this file.

  Collision bits: robot geoms contype=2 conaffinity=1, world geoms (floor, obstacles)
  contype=1 conaffinity=2, so the robot touches the world but never itself, and world geoms
  never touch each other.
-->
<mujoco model="go2">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.005" integrator="implicitfast" cone="pyramidal"/>

  <default>
    <default class="go2">
      <geom contype="0" conaffinity="0" group="2"/>
      <joint type="hinge" armature="0.01" damping="0.0"/>
      <!-- PD position servo of the paper and unitree_rl_gym: kp 20 N.m/rad, kd 0.5 N.m.s/rad -->
      <position kp="20" kv="0.5"/>
      <default class="hip">
        <joint axis="1 0 0" range="-1.0472 1.0472"/>
        <position forcerange="-23.7 23.7"/>
      </default>
      <default class="thigh">
        <joint axis="0 1 0"/>
        <position forcerange="-23.7 23.7"/>
      </default>
      <default class="calf">
        <joint axis="0 1 0" range="-2.7227 -0.83776"/>
        <position forcerange="-45.43 45.43"/>
      </default>
      <default class="collision">
        <geom contype="2" conaffinity="1" group="3" rgba="0.25 0.25 0.3 1"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="0.022" contype="2" conaffinity="1" priority="1" condim="3"
              friction="0.8 0.02 0.01" group="3" rgba="0.1 0.1 0.1 1"/>
      </default>
      <default class="foot_site">
        <site type="sphere" size="0.01" group="4"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" pos="0 0 0.33" childclass="go2">
      <freejoint name="root"/>
      <inertial mass="6.921" pos="0.021112 0 -0.005366"
                quat="-0.000543471 0.713435 -0.00173769 0.700719"
                diaginertia="0.107027 0.0980771 0.0244531"/>
      <geom name="trunk_geom" class="collision" type="box" size="0.19 0.047 0.057"/>
      <geom name="head_geom" class="collision" type="sphere" size="0.047" pos="0.293 0 -0.06"/>
      <site name="imu" pos="-0.02557 0 0.04232" size="0.01" group="4"/>
      <body name="FL_hip" pos="0.1934 0.0465 0">
        <inertial mass="0.678" pos="-0.0054 0.00194 -0.000105" diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="FL_hip_joint" class="hip"/>
        <geom name="FL_hip_geom" class="collision" type="cylinder" size="0.046 0.02" pos="0 0.08 0" quat="0.707107 0.707107 0 0"/>
        <body name="FL_thigh" pos="0 0.0955 0">
          <inertial mass="1.152" pos="-0.00374 -0.0223 -0.0327" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="FL_thigh_joint" class="thigh" range="-1.5708 3.4907"/>
          <geom name="FL_thigh_geom" class="collision" type="box" size="0.017 0.0125 0.1" pos="-0.005 0 -0.1065"/>
          <body name="FL_calf" pos="0 0 -0.213">
            <inertial mass="0.241352" pos="0.00629595 -0.000622121 -0.141417" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="FL_calf_joint" class="calf"/>
            <geom name="FL_calf_geom" class="collision" type="capsule" size="0.012" fromto="0.008 0 -0.01 -0.002 0 -0.185"/>
            <geom name="FL_foot_geom" class="foot" pos="-0.002 0 -0.213"/>
            <site name="FL_foot_site" class="foot_site" pos="-0.002 0 -0.213"/>
          </body>
        </body>
      </body>
      <body name="FR_hip" pos="0.1934 -0.0465 0">
        <inertial mass="0.678" pos="-0.0054 -0.00194 -0.000105" diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="FR_hip_joint" class="hip"/>
        <geom name="FR_hip_geom" class="collision" type="cylinder" size="0.046 0.02" pos="0 -0.08 0" quat="0.707107 0.707107 0 0"/>
        <body name="FR_thigh" pos="0 -0.0955 0">
          <inertial mass="1.152" pos="-0.00374 0.0223 -0.0327" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="FR_thigh_joint" class="thigh" range="-1.5708 3.4907"/>
          <geom name="FR_thigh_geom" class="collision" type="box" size="0.017 0.0125 0.1" pos="-0.005 0 -0.1065"/>
          <body name="FR_calf" pos="0 0 -0.213">
            <inertial mass="0.241352" pos="0.00629595 0.000622121 -0.141417" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="FR_calf_joint" class="calf"/>
            <geom name="FR_calf_geom" class="collision" type="capsule" size="0.012" fromto="0.008 0 -0.01 -0.002 0 -0.185"/>
            <geom name="FR_foot_geom" class="foot" pos="-0.002 0 -0.213"/>
            <site name="FR_foot_site" class="foot_site" pos="-0.002 0 -0.213"/>
          </body>
        </body>
      </body>
      <body name="RL_hip" pos="-0.1934 0.0465 0">
        <inertial mass="0.678" pos="0.0054 0.00194 -0.000105" diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="RL_hip_joint" class="hip"/>
        <geom name="RL_hip_geom" class="collision" type="cylinder" size="0.046 0.02" pos="0 0.08 0" quat="0.707107 0.707107 0 0"/>
        <body name="RL_thigh" pos="0 0.0955 0">
          <inertial mass="1.152" pos="-0.00374 -0.0223 -0.0327" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="RL_thigh_joint" class="thigh" range="-0.5236 4.5379"/>
          <geom name="RL_thigh_geom" class="collision" type="box" size="0.017 0.0125 0.1" pos="-0.005 0 -0.1065"/>
          <body name="RL_calf" pos="0 0 -0.213">
            <inertial mass="0.241352" pos="0.00629595 -0.000622121 -0.141417" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="RL_calf_joint" class="calf"/>
            <geom name="RL_calf_geom" class="collision" type="capsule" size="0.012" fromto="0.008 0 -0.01 -0.002 0 -0.185"/>
            <geom name="RL_foot_geom" class="foot" pos="-0.002 0 -0.213"/>
            <site name="RL_foot_site" class="foot_site" pos="-0.002 0 -0.213"/>
          </body>
        </body>
      </body>
      <body name="RR_hip" pos="-0.1934 -0.0465 0">
        <inertial mass="0.678" pos="0.0054 -0.00194 -0.000105" diaginertia="0.00088403 0.000596003 0.000479967"/>
        <joint name="RR_hip_joint" class="hip"/>
        <geom name="RR_hip_geom" class="collision" type="cylinder" size="0.046 0.02" pos="0 -0.08 0" quat="0.707107 0.707107 0 0"/>
        <body name="RR_thigh" pos="0 -0.0955 0">
          <inertial mass="1.152" pos="-0.00374 0.0223 -0.0327" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="RR_thigh_joint" class="thigh" range="-0.5236 4.5379"/>
          <geom name="RR_thigh_geom" class="collision" type="box" size="0.017 0.0125 0.1" pos="-0.005 0 -0.1065"/>
          <body name="RR_calf" pos="0 0 -0.213">
            <inertial mass="0.241352" pos="0.00629595 0.000622121 -0.141417" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="RR_calf_joint" class="calf"/>
            <geom name="RR_calf_geom" class="collision" type="capsule" size="0.012" fromto="0.008 0 -0.01 -0.002 0 -0.185"/>
            <geom name="RR_foot_geom" class="foot" pos="-0.002 0 -0.213"/>
            <site name="RR_foot_site" class="foot_site" pos="-0.002 0 -0.213"/>
          </body>
        </body>
      </body>

    </body>
  </worldbody>

  <keyframe>
    <!-- default stand pose of unitree_rl_gym's Go2 config, feet just above the floor -->
    <key name="home" qpos="0 0 0.33 1 0 0 0  0.1 0.8 -1.5  -0.1 0.8 -1.5  0.1 1.0 -1.5  -0.1 1.0 -1.5"
         ctrl="0.1 0.8 -1.5  -0.1 0.8 -1.5  0.1 1.0 -1.5  -0.1 1.0 -1.5"/>
  </keyframe>

  <actuator>
    <position name="FL_hip" joint="FL_hip_joint" class="hip" ctrlrange="-1.0472 1.0472"/>
    <position name="FL_thigh" joint="FL_thigh_joint" class="thigh" ctrlrange="-1.5708 3.4907"/>
    <position name="FL_calf" joint="FL_calf_joint" class="calf" ctrlrange="-2.7227 -0.83776"/>
    <position name="FR_hip" joint="FR_hip_joint" class="hip" ctrlrange="-1.0472 1.0472"/>
    <position name="FR_thigh" joint="FR_thigh_joint" class="thigh" ctrlrange="-1.5708 3.4907"/>
    <position name="FR_calf" joint="FR_calf_joint" class="calf" ctrlrange="-2.7227 -0.83776"/>
    <position name="RL_hip" joint="RL_hip_joint" class="hip" ctrlrange="-1.0472 1.0472"/>
    <position name="RL_thigh" joint="RL_thigh_joint" class="thigh" ctrlrange="-0.5236 4.5379"/>
    <position name="RL_calf" joint="RL_calf_joint" class="calf" ctrlrange="-2.7227 -0.83776"/>
    <position name="RR_hip" joint="RR_hip_joint" class="hip" ctrlrange="-1.0472 1.0472"/>
    <position name="RR_thigh" joint="RR_thigh_joint" class="thigh" ctrlrange="-0.5236 4.5379"/>
    <position name="RR_calf" joint="RR_calf_joint" class="calf" ctrlrange="-2.7227 -0.83776"/>
  </actuator>

  <sensor>
    <framepos name="FL_foot_pos" objtype="site" objname="FL_foot_site"/>
    <framepos name="FR_foot_pos" objtype="site" objname="FR_foot_site"/>
    <framepos name="RL_foot_pos" objtype="site" objname="RL_foot_site"/>
    <framepos name="RR_foot_pos" objtype="site" objname="RR_foot_site"/>
    <framelinvel name="FL_foot_vel" objtype="site" objname="FL_foot_site"/>
    <framelinvel name="FR_foot_vel" objtype="site" objname="FR_foot_site"/>
    <framelinvel name="RL_foot_vel" objtype="site" objname="RL_foot_site"/>
    <framelinvel name="RR_foot_vel" objtype="site" objname="RR_foot_site"/>
    <actuatorfrc name="FL_hip_torque" actuator="FL_hip"/>
    <actuatorfrc name="FL_thigh_torque" actuator="FL_thigh"/>
    <actuatorfrc name="FL_calf_torque" actuator="FL_calf"/>
    <actuatorfrc name="FR_hip_torque" actuator="FR_hip"/>
    <actuatorfrc name="FR_thigh_torque" actuator="FR_thigh"/>
    <actuatorfrc name="FR_calf_torque" actuator="FR_calf"/>
    <actuatorfrc name="RL_hip_torque" actuator="RL_hip"/>
    <actuatorfrc name="RL_thigh_torque" actuator="RL_thigh"/>
    <actuatorfrc name="RL_calf_torque" actuator="RL_calf"/>
    <actuatorfrc name="RR_hip_torque" actuator="RR_hip"/>
    <actuatorfrc name="RR_thigh_torque" actuator="RR_thigh"/>
    <actuatorfrc name="RR_calf_torque" actuator="RR_calf"/>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
  </sensor>
</mujoco>
