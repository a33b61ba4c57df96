<!-- MetaWorld v2 soccer from primitives: MetaWorld's ball (radius 0.026, 0.04 kg) on a free
     joint, and a goal on a mocap body so that each episode can move it without a batched
     model (the goal pose then travels in mjx.Data and in every stored FrameState).
     The goal mouth faces the robot (-y), 0.2 wide, its centre 0.1 behind the goal line,
     as MetaWorld's reward assumes. The table top is one plane (the table and its surround).
     The ball's joint damping (3e-4) stands in for rolling resistance: a ball rolling on
     a plane without it never stops, and a flick from random actions would roll it home
     (it stops within about 0.13 s here).
     The episode's starting ball position is kept on a third mocap body, ball_start, with
     no geoms (nothing collides with it or draws it): the dense reward's margins are
     distances from the episode's start, so they must travel in mjx.Data.
     Contacts: ball-table, ball-claws (their flat box pads), ball-goal walls, nothing else. -->
<mujoco model="soccer">
  <include file="sawyer_gripper.xml"/>
  <asset>
    <material name="table" rgba="0.62 0.47 0.33 1"/>
    <material name="ball" rgba="0.95 0.95 0.95 1"/>
    <material name="frame" rgba="0.92 0.92 0.92 1"/>
    <material name="net" rgba="0.25 0.42 0.8 1"/>
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0 0 1" material="table"/>
    <camera name="soccer" pos="0 0.36 0.44" xyaxes="1 0 0 0 0.7483 0.6633" fovy="42"/>
    <body name="soccer_ball" pos="0 0.6 0.026">
      <joint name="ball" type="free" damping="3e-4"/>
      <geom name="ball" type="sphere" size="0.026" mass="0.04" material="ball"/>
    </body>
    <body name="goal_whole" mocap="true" pos="0 0.9 0">
      <geom name="goal_back" type="box" pos="0 0.05 0.04" size="0.105 0.005 0.04" material="net"/>
      <geom name="goal_left" type="box" pos="-0.105 -0.025 0.04" size="0.005 0.075 0.04" material="net"/>
      <geom name="goal_right" type="box" pos="0.105 -0.025 0.04" size="0.005 0.075 0.04" material="net"/>
      <geom name="post_left" type="capsule" fromto="-0.105 -0.1 0 -0.105 -0.1 0.085" size="0.006" material="frame"/>
      <geom name="post_right" type="capsule" fromto="0.105 -0.1 0 0.105 -0.1 0.085" size="0.006" material="frame"/>
      <geom name="crossbar" type="capsule" fromto="-0.105 -0.1 0.085 0.105 -0.1 0.085" size="0.006" material="frame"/>
    </body>
    <body name="ball_start" mocap="true" pos="0 0.6 0.026"/>
  </worldbody>
  <contact>
    <pair geom1="ball" geom2="table" condim="3"/>
    <pair geom1="ball" geom2="rightpad_box" condim="3" solref="0.0125 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="ball" geom2="leftpad_box" condim="3" solref="0.0125 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="ball" geom2="goal_back" condim="1"/>
    <pair geom1="ball" geom2="goal_left" condim="1"/>
    <pair geom1="ball" geom2="goal_right" condim="1"/>
  </contact>
</mujoco>
