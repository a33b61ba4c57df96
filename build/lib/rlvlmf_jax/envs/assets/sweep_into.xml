<!-- MetaWorld v2 sweep-into (sawyer_table_with_hole) from primitives: the table top is
     MetaWorld's four slabs around a 0.16 m square hole centred at (0, 0.84), with the top
     at z = 0, and a 2 cm pit below the hole (a dark plane, seen only through the hole).
     MetaWorld's cube (0.04 m, 0.01 kg) has a huge rotational inertia there, so it never
     turns; here it translates on three slide joints instead, and the viscous damping on
     x and y stands in for its table friction. It rests on four small feet (group 3,
     inside the cube) so that box-box contacts (slow in MJX) are not needed: the cube
     drops into the hole once all four are over it, as a cube that cannot tip would.
     Contacts: feet against slabs and pit floor (frictionless), cube against the claws. -->
<mujoco model="sweep_into">
  <include file="sawyer_gripper.xml"/>
  <asset>
    <material name="table" rgba="0.62 0.47 0.33 1"/>
    <material name="hole" rgba="0.06 0.06 0.07 1"/>
    <material name="cube" rgba="0.1 0.72 0.22 1"/>
  </asset>
  <default>
    <default class="foot">
      <geom type="sphere" size="0.004" group="3" mass="0" material="cube"/>
    </default>
  </default>
  <worldbody>
    <geom name="pit_floor" type="plane" pos="0 0 -0.02" size="0 0 1" material="hole"/>
    <geom name="slab_left" type="box" pos="-0.79 0.6 -0.02" size="0.71 1.1 0.02" material="table"/>
    <geom name="slab_right" type="box" pos="0.79 0.6 -0.02" size="0.71 1.1 0.02" material="table"/>
    <geom name="slab_front" type="box" pos="0 0.13 -0.02" size="0.08 0.63 0.02" material="table"/>
    <geom name="slab_back" type="box" pos="0 1.31 -0.02" size="0.08 0.39 0.02" material="table"/>
    <camera name="sweep" pos="0 0.44 0.42" xyaxes="1 0 0 0 0.8229 0.5682" fovy="45"/>
    <body name="obj" pos="0 0.6 0.02">
      <joint name="obj_x" type="slide" axis="1 0 0" damping="1"/>
      <joint name="obj_y" type="slide" axis="0 1 0" damping="1"/>
      <joint name="obj_z" type="slide" axis="0 0 1"/>
      <geom name="objGeom" type="box" size="0.02 0.02 0.02" mass="0.01" material="cube"/>
      <geom name="foot_a" class="foot" pos="0.016 0.016 -0.016"/>
      <geom name="foot_b" class="foot" pos="-0.016 0.016 -0.016"/>
      <geom name="foot_c" class="foot" pos="0.016 -0.016 -0.016"/>
      <geom name="foot_d" class="foot" pos="-0.016 -0.016 -0.016"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="objGeom" geom2="rightpad" condim="3" friction="2 2 0.005 0.0001 0.0001" solref="0.0125 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="objGeom" geom2="leftpad" condim="3" friction="2 2 0.005 0.0001 0.0001" solref="0.0125 1" solimp="0.95 0.99 0.001"/>
    <pair geom1="foot_a" geom2="pit_floor" condim="1"/>
    <pair geom1="foot_b" geom2="pit_floor" condim="1"/>
    <pair geom1="foot_c" geom2="pit_floor" condim="1"/>
    <pair geom1="foot_d" geom2="pit_floor" condim="1"/>
    <pair geom1="foot_a" geom2="slab_left" condim="1"/>
    <pair geom1="foot_b" geom2="slab_left" condim="1"/>
    <pair geom1="foot_c" geom2="slab_left" condim="1"/>
    <pair geom1="foot_d" geom2="slab_left" condim="1"/>
    <pair geom1="foot_a" geom2="slab_right" condim="1"/>
    <pair geom1="foot_b" geom2="slab_right" condim="1"/>
    <pair geom1="foot_c" geom2="slab_right" condim="1"/>
    <pair geom1="foot_d" geom2="slab_right" condim="1"/>
    <pair geom1="foot_a" geom2="slab_front" condim="1"/>
    <pair geom1="foot_b" geom2="slab_front" condim="1"/>
    <pair geom1="foot_c" geom2="slab_front" condim="1"/>
    <pair geom1="foot_d" geom2="slab_front" condim="1"/>
    <pair geom1="foot_a" geom2="slab_back" condim="1"/>
    <pair geom1="foot_b" geom2="slab_back" condim="1"/>
    <pair geom1="foot_c" geom2="slab_back" condim="1"/>
    <pair geom1="foot_d" geom2="slab_back" condim="1"/>
  </contact>
</mujoco>
