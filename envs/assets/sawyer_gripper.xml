<!-- The part of MetaWorld's Sawyer scene that its policies control: a mocap body welded to
     the hand, and two slide-joint claws driven by motors with the action's last entry
     (ctrl = [grip, -grip], as MetaWorld's do_simulation). The arm is not simulated.
     Claw ranges are MetaWorld's (0..0.04 and -0.03..0). MetaWorld's claws are position
     servos (kp 400 against damping 1000 and 100 kg of armature) that close in about 14
     steps (about 0.3 m/s); these are 10 N motors against damping 100, about 0.1 m/s and
     32 steps to close: MetaWorld's force would push the claws deep into a 40 g ball
     through MJX's soft contacts, and 10 N already holds ten times what any object here
     weighs.
     Spliced at the top of each MetaWorld task scene by rlvlmf_jax.envs.sawyer, so the hand
     takes qpos[0:7] and the claws qpos[7:9].
     Every gripper geom is in group 2: hidden from the VLM's and reward model's images, as
     the authors rendered the robot transparent. Each claw carries two pads, and only
     explicit <pair>s in each scene let either touch anything: a capsule with MetaWorld's
     pad length (cheap in MJX; drawer-open and sweep-into use it), and a box of MetaWorld's
     pad size (3 cm wide, 6 mm thick, 9 cm long) that soccer uses. A thin capsule cannot
     push a ball: pushed 3 mm off its axis, the ball slides off sideways and ends 3 cm to
     the side, 11 cm short; the flat pad pushes it straight from up to 1 cm off centre. -->
<mujocoinclude>
  <compiler angle="radian" autolimits="true"/>
  <!-- MetaWorld steps 5 x 2.5 ms per action; two 6.25 ms substeps give the same 12.5 ms
       env step at 2.5x less cost (see docs/metaworld.md for the stability check). -->
  <option timestep="0.00625" iterations="6" ls_iterations="8" solver="Newton" cone="pyramidal"/>
  <visual>
    <global offwidth="640" offheight="640"/>
  </visual>
  <asset>
    <material name="gripper" rgba="0.55 0.55 0.6 1"/>
    <material name="claw" rgba="0.15 0.15 0.17 1"/>
  </asset>
  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="gripper">
      <geom group="2" material="gripper" mass="0"/>
    </default>
  </default>
  <worldbody>
    <light name="sun" directional="true" pos="0.3 0.2 2" dir="-0.3 0.2 -1" diffuse="0.8 0.8 0.8"/>
    <body name="mocap" mocap="true" pos="0 0.6 0.2"/>
    <body name="hand" pos="0 0.6 0.2" gravcomp="1">
      <freejoint name="hand"/>
      <inertial pos="0 0 0.05" mass="0.5" diaginertia="1e-3 1e-3 1e-3"/>
      <geom class="gripper" name="palm" type="box" pos="0 0 0.06" size="0.02 0.065 0.012"/>
      <geom class="gripper" name="wrist" type="cylinder" pos="0 0 0.1" size="0.03 0.03"/>
      <body name="rightclaw" pos="0 -0.05 0" gravcomp="1">
        <joint name="r_close" type="slide" axis="0 1 0" range="0 0.04" armature="1" damping="100"/>
        <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
        <geom class="gripper" name="rightpad" type="capsule" fromto="0 0 -0.037 0 0 0.05"
              size="0.008" material="claw" friction="2 0.1 0.002"/>
        <geom class="gripper" name="rightpad_box" type="box" size="0.015 0.003 0.045"
              material="claw" friction="2 0.1 0.002"/>
        <site name="rightEndEffector" pos="0 0 -0.045" size="0.005"/>
      </body>
      <body name="leftclaw" pos="0 0.05 0" gravcomp="1">
        <joint name="l_close" type="slide" axis="0 1 0" range="-0.03 0" armature="1" damping="100"/>
        <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>
        <geom class="gripper" name="leftpad" type="capsule" fromto="0 0 -0.037 0 0 0.05"
              size="0.008" material="claw" friction="2 0.1 0.002"/>
        <geom class="gripper" name="leftpad_box" type="box" size="0.015 0.003 0.045"
              material="claw" friction="2 0.1 0.002"/>
        <site name="leftEndEffector" pos="0 0 -0.045" size="0.005"/>
      </body>
    </body>
  </worldbody>
  <equality>
    <weld name="mocap_weld" body1="mocap" body2="hand" solref="0.02 1"/>
  </equality>
  <actuator>
    <motor name="r_close" joint="r_close" gear="10" ctrlrange="-1 1"/>
    <motor name="l_close" joint="l_close" gear="10" ctrlrange="-1 1"/>
  </actuator>
</mujocoinclude>
