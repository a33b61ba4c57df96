<!-- Pass Water: the rigid part of the scene only -- a table and the red target circle.
     The glass and the water are drawn by rlvlmf_jax/render/particles.py (water as
     splatted spheres, glass as translucent boxes), so MJX here only poses the camera. -->
<mujoco model="pass_water">
  <option timestep="0.01">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="640"/>
  </visual>
  <asset>
    <material name="table" rgba="0.72 0.66 0.56 1"/>
    <material name="target" rgba="0.90 0.08 0.08 1"/>
  </asset>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <geom name="table" type="plane" size="4 4 0.05" material="table"/>
    <geom name="target" type="cylinder" pos="0.6 0 0.001" size="0.05 0.001" material="target"/>
    <camera name="side" pos="0.3 -0.91 0.6" xyaxes="1 0 0 0 0.523 0.852" fovy="50"/>
    <!-- MJX's kinematics refuses a model with no degree of freedom: one idle slider. -->
    <body name="anchor">
      <joint name="anchor" type="slide" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
    </body>
  </worldbody>
</mujoco>
