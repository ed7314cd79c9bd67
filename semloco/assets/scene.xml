<!--
  The semloco scene: the Go2 on a flat floor. Obstacles are added by semloco.envs at build
  time (static world boxes, one pool per environment). Contact sensors carry contacts through
  mujoco.rollout, which returns state and sensor data but not the contact list.
-->
<mujoco model="go2_scene">
  <include file="go2.xml"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="1280" offheight="720"/>
  </visual>

  <asset>
    <texture type="2d" name="grid" builtin="checker" rgb1="0.82 0.82 0.8" rgb2="0.72 0.72 0.7" width="300" height="300"/>
    <material name="grid" texture="grid" texrepeat="8 8" texuniform="true" reflectance="0.05"/>
  </asset>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="2" friction="1.0 0.005 0.0001"/>
  </worldbody>

  <sensor>
    <contact name="FL_foot_floor" geom1="FL_foot_geom" geom2="floor" data="found" num="1"/>
    <contact name="FR_foot_floor" geom1="FR_foot_geom" geom2="floor" data="found" num="1"/>
    <contact name="RL_foot_floor" geom1="RL_foot_geom" geom2="floor" data="found" num="1"/>
    <contact name="RR_foot_floor" geom1="RR_foot_geom" geom2="floor" data="found" num="1"/>
    <contact name="FL_foot_any" geom1="FL_foot_geom" data="found" num="1"/>
    <contact name="FR_foot_any" geom1="FR_foot_geom" data="found" num="1"/>
    <contact name="RL_foot_any" geom1="RL_foot_geom" data="found" num="1"/>
    <contact name="RR_foot_any" geom1="RR_foot_geom" data="found" num="1"/>
    <contact name="trunk_any" body1="base" data="found" num="1"/>
    <contact name="FL_hip_any" geom1="FL_hip_geom" data="found" num="1"/>
    <contact name="FL_thigh_any" geom1="FL_thigh_geom" data="found" num="1"/>
    <contact name="FL_calf_any" geom1="FL_calf_geom" data="found" num="1"/>
    <contact name="FR_hip_any" geom1="FR_hip_geom" data="found" num="1"/>
    <contact name="FR_thigh_any" geom1="FR_thigh_geom" data="found" num="1"/>
    <contact name="FR_calf_any" geom1="FR_calf_geom" data="found" num="1"/>
    <contact name="RL_hip_any" geom1="RL_hip_geom" data="found" num="1"/>
    <contact name="RL_thigh_any" geom1="RL_thigh_geom" data="found" num="1"/>
    <contact name="RL_calf_any" geom1="RL_calf_geom" data="found" num="1"/>
    <contact name="RR_hip_any" geom1="RR_hip_geom" data="found" num="1"/>
    <contact name="RR_thigh_any" geom1="RR_thigh_geom" data="found" num="1"/>
    <contact name="RR_calf_any" geom1="RR_calf_geom" data="found" num="1"/>
  </sensor>
</mujoco>
