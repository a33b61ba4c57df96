<!-- CartPole as the RL-VLM-F authors ran it: Gym's masses and lengths, a continuous
     force on the cart, no contacts. The camera tracks the cart so it stays centred. -->
<mujoco model="cartpole">
  <option timestep="0.01" integrator="Euler">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="640"/>
  </visual>
  <asset>
    <material name="floor" rgba="0.80 0.82 0.85 1"/>
    <material name="rail" rgba="0.55 0.55 0.58 1"/>
    <material name="cart" rgba="0.06 0.06 0.06 1"/>
    <material name="pole" rgba="0.55 0.33 0.15 1"/>
    <material name="marker" rgba="0.35 0.35 0.38 1"/>
  </asset>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" material="floor"/>
    <geom name="rail" type="capsule" fromto="-2.4 0.12 1 2.4 0.12 1" size="0.025" material="rail"/>
    <geom name="stop_left" type="box" pos="-2.4 0.12 0.5" size="0.04 0.04 0.5" material="marker"/>
    <geom name="stop_right" type="box" pos="2.4 0.12 0.5" size="0.04 0.04 0.5" material="marker"/>
    <body name="cart" pos="0 0 1">
      <joint name="slider" type="slide" axis="1 0 0"/>
      <geom name="cart" type="box" size="0.25 0.12 0.12" mass="1.0" material="cart"/>
      <camera name="track" mode="track" pos="0 -4.2 0.45" xyaxes="1 0 0 0 0.05 1" fovy="40"/>
      <body name="pole" pos="0 -0.16 0">
        <joint name="hinge" type="hinge" axis="0 1 0"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 1" size="0.04" mass="0.1" material="pole"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="push" joint="slider" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
