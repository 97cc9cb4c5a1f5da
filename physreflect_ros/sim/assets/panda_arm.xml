<!-- 7-DoF arm with Franka Panda kinematics (link offsets, joint ranges, velocity and torque limits
     from the Panda datasheet), a parallel-jaw gripper, a wrist force-torque site and a wrist camera.
     Written for physreflect_ros (no mesh files): capsules for visuals, simple boxes for collisions.

     Naming contract that the simulator relies on (another arm MJCF passed as mjcf_path must keep it):
       joints   joint1..joint7 (hinge), finger_left / finger_right (slide, 0 = closed, 0.04 = open)
       actuators act1..act7 (position servos on joint1..7), act_finger_left / act_finger_right
       sites    tcp (tool centre point between the finger pads, z = approach axis, y = closing axis),
                ft_site (wrist flange, where the force-torque sensor sits)
       sensors  ft_force, ft_torque (on ft_site), body 'hand' is the subtree the F/T sensor carries
       camera   wrist_cam
     Collision bits: arm geoms contype=2 conaffinity=1 so the arm never collides with itself but does
     collide with the table, fixtures and objects (contype=1 conaffinity=1). -->
<mujoco model="panda_arm">
  <default>
    <default class="arm">
      <joint armature="0.1" damping="1" axis="0 0 1"/>
      <position inheritrange="1"/>
      <default class="arm_visual">
        <geom type="capsule" contype="0" conaffinity="0" group="1" density="0" rgba="0.93 0.93 0.93 1"/>
      </default>
      <default class="arm_collision">
        <geom contype="2" conaffinity="1" group="3" density="0" condim="3" rgba="0.5 0.5 0.9 0.3"/>
      </default>
      <default class="finger_pad">
        <geom type="box" contype="2" conaffinity="1" group="1" density="0" condim="4" friction="1.6 0.02 0.0005"
              solref="0.01 1" solimp="0.95 0.99 0.001" priority="1" rgba="0.15 0.15 0.15 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="arm" pos="0 0 0">
      <geom class="arm_visual" fromto="0 0 0 0 0 0.14" size="0.07" rgba="0.9 0.9 0.9 1"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial pos="0 -0.04 -0.05" mass="4.97" diaginertia="0.70 0.70 0.009"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom class="arm_visual" fromto="0 0 -0.19 0 0 0" size="0.06"/>
        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <inertial pos="0 -0.07 0.03" mass="0.646" diaginertia="0.008 0.028 0.025"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom class="arm_visual" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <geom class="arm_visual" fromto="0 0 0 0 -0.19 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
            <inertial pos="0.04 0.03 -0.07" mass="3.228" diaginertia="0.037 0.036 0.011"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom class="arm_visual" fromto="0 0 -0.12 0 0 0" size="0.055"/>
            <geom class="arm_visual" fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial pos="-0.05 0.1 0.03" mass="3.587" diaginertia="0.026 0.025 0.011"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom class="arm_visual" fromto="0 0 -0.05 0 0 0.05" size="0.055"/>
              <geom class="arm_visual" fromto="0 0 0 -0.0825 0.12 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
                <inertial pos="0 0.04 -0.1" mass="1.226" diaginertia="0.036 0.029 0.009"/>
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom class="arm_visual" fromto="0 0 -0.25 0 0 -0.02" size="0.05"/>
                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <inertial pos="0.06 -0.01 0.01" mass="1.666" diaginertia="0.002 0.004 0.005"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom class="arm_visual" fromto="0 0 -0.04 0 0 0.04" size="0.05"/>
                  <geom class="arm_visual" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                    <inertial pos="0 0 0.08" mass="0.735" diaginertia="0.012 0.01 0.005"/>
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom class="arm_visual" fromto="0 0 -0.03 0 0 0.1" size="0.045"/>
                    <geom class="arm_collision" type="capsule" fromto="0 0 0.02 0 0 0.08" size="0.045"/>
                    <site name="ft_site" pos="0 0 0.107" size="0.01" rgba="1 0 0 1"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom class="arm_visual" type="box" pos="0 0 0.03" size="0.025 0.095 0.028" rgba="0.9 0.9 0.9 1"/>
                      <geom class="arm_collision" type="box" pos="0 0 0.03" size="0.025 0.095 0.028"/>
                      <camera name="wrist_cam" pos="0.06 0 0.02" xyaxes="0 -1 0 0.8 0 0.6" fovy="70"/>
                      <site name="tcp" pos="0 0 0.1034" size="0.006" rgba="0 1 0 1"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 0.01 0.027" mass="0.05" diaginertia="2.4e-05 2.4e-05 6e-06"/>
                        <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.04" armature="0.05" damping="5"/>
                        <geom name="pad_left" class="finger_pad" pos="0 0.007 0.0275" size="0.011 0.007 0.0275"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 -0.01 0.027" mass="0.05" diaginertia="2.4e-05 2.4e-05 6e-06"/>
                        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.04" armature="0.05" damping="5"/>
                        <geom name="pad_right" class="finger_pad" pos="0 -0.007 0.0275" size="0.011 0.007 0.0275"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- position servos with Panda torque limits (87 N m shoulder/elbow, 12 N m wrist); the finger
       servo saturates at 35 N per finger (Panda: 70 N continuous grip) so a closed command squeezes with a bounded grip force -->
  <actuator>
    <position name="act1" joint="joint1" class="arm" kp="2500" kv="180" forcerange="-87 87"/>
    <position name="act2" joint="joint2" class="arm" kp="2500" kv="180" forcerange="-87 87"/>
    <position name="act3" joint="joint3" class="arm" kp="2000" kv="150" forcerange="-87 87"/>
    <position name="act4" joint="joint4" class="arm" kp="2000" kv="150" forcerange="-87 87"/>
    <position name="act5" joint="joint5" class="arm" kp="500" kv="40" forcerange="-12 12"/>
    <position name="act6" joint="joint6" class="arm" kp="500" kv="40" forcerange="-12 12"/>
    <position name="act7" joint="joint7" class="arm" kp="300" kv="25" forcerange="-12 12"/>
    <position name="act_finger_left" joint="finger_left" class="arm" kp="3000" kv="60" forcerange="-35 35"/>
    <position name="act_finger_right" joint="finger_right" class="arm" kp="3000" kv="60" forcerange="-35 35"/>
  </actuator>

  <sensor>
    <force name="ft_force" site="ft_site"/>
    <torque name="ft_torque" site="ft_site"/>
  </sensor>
</mujoco>
