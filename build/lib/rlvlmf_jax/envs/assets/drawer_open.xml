<!-- MetaWorld v2 drawer-open from primitives: MetaWorld's cabinet and drawer collision boxes
     (sizes and offsets of drawer.xml), the drawer on MetaWorld's slide joint (range
     -0.16..0 along y, damping 2) and its handle (a bar 0.1 m wide on two posts, radius
     0.009). The cabinet is a mocap body so each episode can place it without a batched
     model. MJX places mocap bodies after walking the kinematic tree, so a mocap body's
     children would not follow it: the drawer is a separate body whose extra slide joint
     along x (damped to stay put) is set to the cabinet's x at reset. The drawer's
     inertial frame puts its centre of mass 1 cm in front of the link origin, so that MetaWorld's handle point (COM + (0, -0.16, 0)) lies 2 cm in front of
     the bar, where MetaWorld's policy puts the hand to hook it.
     Contacts: the claws against the handle, the drawer front and the cabinet top, all
     frictionless (the hand pulls by hooking). -->
<mujoco model="drawer_open">
  <include file="sawyer_gripper.xml"/>
  <asset>
    <material name="table" rgba="0.62 0.47 0.33 1"/>
    <material name="cabinet" rgba="0.35 0.6 0.36 1"/>
    <material name="drawer" rgba="0.42 0.68 0.42 1"/>
    <material name="handle" rgba="0.8 0.8 0.8 1"/>
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0 0 1" material="table"/>
    <camera name="drawer" pos="-0.4 0.3 0.4" xyaxes="0.7474 -0.6644 0 0.3118 0.3508 0.8830" fovy="45"/>
    <body name="drawer" mocap="true" pos="0 0.9 0">
      <geom name="case_left" type="box" pos="-0.11 0 0.084" size="0.008 0.1 0.084" material="cabinet"/>
      <geom name="case_right" type="box" pos="0.11 0 0.084" size="0.008 0.1 0.084" material="cabinet"/>
      <geom name="case_back" type="box" pos="0 0.092 0.076" size="0.102 0.008 0.076" material="cabinet"/>
      <geom name="case_top" type="box" pos="0 0 0.16" size="0.102 0.1 0.008" material="cabinet"/>
    </body>
    <body name="drawer_link" pos="0 0.89 0.09">
      <joint name="drawer_x" type="slide" axis="1 0 0" damping="10000"/>
      <joint name="goal_slidey" type="slide" axis="0 1 0" range="-0.16 0" damping="2" armature="0.001"/>
      <inertial pos="0 -0.01 0" mass="0.38" diaginertia="0.0015 0.0015 0.0015"/>
      <geom name="drawer_front" type="box" pos="0 -0.082 0.008" size="0.1 0.008 0.052" material="drawer"/>
      <geom name="drawer_left" type="box" pos="-0.092 0 0.008" size="0.008 0.074 0.052" material="drawer"/>
      <geom name="drawer_right" type="box" pos="0.092 0 0.008" size="0.008 0.074 0.052" material="drawer"/>
      <geom name="drawer_bottom" type="box" pos="0 0 -0.052" size="0.1 0.09 0.008" material="drawer"/>
      <geom name="handle" type="capsule" fromto="-0.05 -0.15 0 0.05 -0.15 0" size="0.009" material="handle"/>
      <geom name="post_left" type="capsule" fromto="-0.05 -0.15 0 -0.05 -0.09 0" size="0.009" material="handle"/>
      <geom name="post_right" type="capsule" fromto="0.05 -0.15 0 0.05 -0.09 0" size="0.009" material="handle"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="rightpad" geom2="handle" condim="1"/>
    <pair geom1="leftpad" geom2="handle" condim="1"/>
    <pair geom1="rightpad" geom2="post_left" condim="1"/>
    <pair geom1="leftpad" geom2="post_left" condim="1"/>
    <pair geom1="rightpad" geom2="post_right" condim="1"/>
    <pair geom1="leftpad" geom2="post_right" condim="1"/>
    <pair geom1="rightpad" geom2="drawer_front" condim="1"/>
    <pair geom1="leftpad" geom2="drawer_front" condim="1"/>
    <pair geom1="rightpad" geom2="case_top" condim="1"/>
    <pair geom1="leftpad" geom2="case_top" condim="1"/>
  </contact>
</mujoco>
