<!-- Two-finger parallel gripper with a GelSight-like tactile pad on each finger.

Frame: +z points from the palm towards the fingertips (the approach direction), the fingers
close along y. The site "tcp" (tool centre point) lies between the pad centres. Each pad body
carries a primitive box that collides and a non-colliding plate mesh read by MuJoCo's native
tactile sensor; the sensing face is the pad body's -z side, turned towards the grasp. The finger
actuators are position servos whose force range the cell sets at run time (the grip force); the
joint damping bounds the finger speed (about 0.1 m/s), so closing on a part gives no impact spike.
-->
<mujoco model="gripper">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="gripper">
      <geom rgba="0.25 0.27 0.30 1" friction="1 0.005 0.0001" solref="0.004 1" condim="3"/>
      <default class="pad">
        <geom rgba="0.85 0.85 0.9 1" friction="1.0 0.01 0.0001" solimp="0.95 0.99 0.0005" solref="0.003 1"/>
      </default>
      <default class="tactile_surface">
        <geom type="mesh" contype="0" conaffinity="0" group="3" rgba="0.2 0.6 0.9 0.4" mass="0"/>
      </default>
    </default>
  </default>
  <asset>
    <!-- 9 x 7 taxels over a 20 x 25 mm pad; the z-scale equals the pad box half-thickness. -->
    <mesh name="pad_plate" builtin="plate" params="7 9" scale="0.010 0.0125 0.002"/>
  </asset>
  <worldbody>
    <body name="palm" childclass="gripper" gravcomp="1">
      <inertial pos="0 0 0" mass="0.4" diaginertia="0.0004 0.0004 0.0004"/>
      <geom name="palm" type="box" size="0.028 0.048 0.012"/>
      <geom name="wrist" type="cylinder" size="0.02 0.02" pos="0 0 -0.03" rgba="0.18 0.19 0.2 1"/>
      <site name="tcp" pos="0 0 0.0545" size="0.004" rgba="1 0.2 0.2 1" group="4"/>
      <site name="palm_frame" pos="0 0 0" size="0.003" group="4"/>
      <body name="finger_left" pos="0 0 0.012" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.035" damping="120" armature="0.01"/>
        <inertial pos="0 0.01 0.03" mass="0.04" diaginertia="1e-5 1e-5 1e-5"/>
        <geom name="finger_left" type="box" size="0.011 0.004 0.03" pos="0 0.008 0.03"/>
        <body name="pad_left" pos="0 0.002 0.0425" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
          <geom name="pad_left" class="pad" type="box" size="0.010 0.0125 0.002" mass="0.002"/>
          <geom name="tactile_left" class="tactile_surface" mesh="pad_plate"/>
        </body>
      </body>
      <body name="finger_right" pos="0 0 0.012" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.035" damping="120" armature="0.01"/>
        <inertial pos="0 -0.01 0.03" mass="0.04" diaginertia="1e-5 1e-5 1e-5"/>
        <geom name="finger_right" type="box" size="0.011 0.004 0.03" pos="0 -0.008 0.03"/>
        <body name="pad_right" pos="0 -0.002 0.0425" quat="0.70710678 0.70710678 0 0" gravcomp="1">
          <geom name="pad_right" class="pad" type="box" size="0.010 0.0125 0.002" mass="0.002"/>
          <geom name="tactile_right" class="tactile_surface" mesh="pad_plate"/>
        </body>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="palm" body2="finger_left"/>
    <exclude body1="palm" body2="finger_right"/>
    <exclude body1="finger_left" body2="finger_right"/>
    <exclude body1="pad_left" body2="pad_right"/>
    <exclude body1="finger_left" body2="pad_right"/>
    <exclude body1="finger_right" body2="pad_left"/>
  </contact>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="1000" kv="10" ctrlrange="-0.05 0.035" forcerange="-15 15"/>
    <position name="finger_right" joint="finger_right" kp="1000" kv="10" ctrlrange="-0.05 0.035" forcerange="-15 15"/>
  </actuator>
  <sensor>
    <tactile name="tactile_left" geom="tactile_left" mesh="pad_plate"/>
    <tactile name="tactile_right" geom="tactile_right" mesh="pad_plate"/>
  </sensor>
</mujoco>
