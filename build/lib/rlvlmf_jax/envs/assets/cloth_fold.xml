<!-- Cloth Fold: the rigid part of the scene only -- a table and the picker that holds the
     cloth's top-left corner. The cloth is particles advanced by envs/particles.py and
     drawn by rlvlmf_jax/render/particles.py; MJX here only poses the picker and the
     camera for the ray-cast renderer, so no contact is ever computed. -->
<mujoco model="cloth_fold">
  <option timestep="0.01">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="640"/>
  </visual>
  <asset>
    <material name="table" rgba="0.42 0.45 0.50 1"/>
    <material name="picker" rgba="0.95 0.95 0.95 1"/>
  </asset>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <geom name="table" type="plane" size="0.7 0.7 0.05" material="table"/>
    <camera name="topdown" pos="0 -0.3 0.9" xyaxes="1 0 0 0 0.949 0.316" fovy="45"/>
    <body name="picker" mocap="true" pos="0 0 0.05">
      <geom name="picker" type="sphere" size="0.012" group="2" material="picker"/>
    </body>
    <!-- MJX's kinematics refuses a model with no degree of freedom: one idle slider. -->
    <body name="anchor">
      <joint name="anchor" type="slide" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
    </body>
  </worldbody>
</mujoco>
