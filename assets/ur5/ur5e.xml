<!--
  UR5e written by hand from Universal Robots' standard DH table (see README.md in this folder); same structure,
  classes, names and conventions as ur5.xml. Units: metres, radians, kilograms. The world frame of this model IS
  the controller's Base frame; the site "flange" IS the DH tool-flange frame (ur_rtde TCP, zero TCP offset).
  Body i carries joint i about its local z axis; body i+1 sits at pos = (a_i, 0, d_i), quat = Rx(alpha_i) in body i.
  DH (m, rad): d1 0.1625, a2 -0.425, a3 -0.3922, d4 0.1333, d5 0.0997, d6 0.0996,
               alpha = (pi/2, 0, 0, pi/2, -pi/2, 0).
-->
<mujoco model="ur5e">
  <compiler angle="radian" autolimits="true"/>
  <option integrator="implicitfast"/>

  <custom>
    <!-- Real-arm limits, joint order shoulder_pan .. wrist_3 (see README.md "Limits"). -->
    <numeric name="joint_speed_limit" data="3.141592653589793 3.141592653589793 3.141592653589793 3.141592653589793 3.141592653589793 3.141592653589793"/>
    <numeric name="joint_accel_limit" data="40 40 40 40 40 40"/>
    <numeric name="joint_torque_limit" data="150 150 150 28 28 28"/>
  </custom>

  <default>
    <default class="ur5e">
      <material specular="0.5" shininess="0.25"/>
      <joint axis="0 0 1" actuatorgravcomp="true" range="-6.283185307179586 6.283185307179586" armature="0.1" damping="0.5"/>
      <position ctrlrange="-6.283185307179586 6.283185307179586" kp="20000" kv="400" forcerange="-150 150"/>
      <default class="size1">
        <joint armature="0.05" damping="0.2"/>
        <position kp="5000" kv="40" forcerange="-28 28"/>
      </default>
      <default class="visual">
        <geom type="cylinder" contype="0" conaffinity="0" group="2" material="ur_blue"/>
      </default>
      <default class="collision">
        <geom type="capsule" group="3" rgba="0.8 0.2 0.2 0.3"/>
      </default>
      <site size="0.005" rgba="1 0 0 1" group="4"/>
    </default>
  </default>

  <asset>
    <model name="probe" file="probe.xml"/>
    <material name="ur_blue" rgba="0.49 0.678 0.8 1"/>
    <material name="ur_grey" rgba="0.75 0.75 0.75 1"/>
    <material name="ur_black" rgba="0.08 0.08 0.08 1"/>
  </asset>

  <worldbody>
    <!-- Base: fixed to the world (the Base frame); its underside is the mounting plane z = 0. -->
    <body name="base" childclass="ur5e">
      <inertial pos="0 0 0.04" mass="2.9" diaginertia="0.0056 0.0056 0.0082"/>
      <geom class="visual" material="ur_grey" size="0.075 0.0425" pos="0 0 0.0425"/>
      <geom name="base_collision" class="collision" type="cylinder" size="0.075 0.0425" pos="0 0 0.0425"/>

      <!-- Link 1: joint 1 about the Base z axis. -->
      <body name="shoulder_link" gravcomp="1">
        <inertial pos="0 -0.00193 0.13689" mass="3.761" diaginertia="0.010267 0.010267 0.00666"/>
        <joint name="shoulder_pan_joint"/>
        <geom class="visual" size="0.06 0.07" pos="0 0 0.16"/>
        <geom class="visual" material="ur_black" size="0.061 0.004" pos="0 0 0.087"/>
        <geom name="shoulder_collision" class="collision" size="0.06 0.04" pos="0 0 0.175"/>

        <!-- Link 2: DH frame 1 = Tz(d1) Rx(pi/2); its z is the shoulder-lift axis (Base -y at q1 = 0). -->
        <body name="upper_arm_link" gravcomp="1" pos="0 0 0.1625" quat="0.7071067811865476 0.7071067811865476 0 0">
          <inertial pos="-0.2125 0 0.11336" mass="8.058" diaginertia="0.0145 0.1286 0.1286"/>
          <joint name="shoulder_lift_joint"/>
          <geom class="visual" size="0.06 0.07" pos="0 0 0.07"/>
          <geom class="visual" material="ur_black" size="0.061 0.004" pos="0 0 0.142"/>
          <geom class="visual" size="0.045 0.2125" pos="-0.2125 0 0.138" quat="0.7071067811865476 0 0.7071067811865476 0"/>
          <geom class="visual" size="0.05 0.06" pos="-0.425 0 0.1"/>
          <geom name="shoulder_lift_collision" class="collision" size="0.06 0.02" pos="0 0 0.08"/>
          <geom name="upper_arm_collision" class="collision" size="0.048" fromto="-0.07 0 0.138 -0.36 0 0.138"/>

          <!-- Link 3: DH frame 2 = Tx(a2) in link 2; z is the elbow axis. -->
          <body name="forearm_link" gravcomp="1" pos="-0.425 0 0">
            <inertial pos="-0.2422 0 0.0265" mass="2.846" diaginertia="0.00225 0.0376 0.0376"/>
            <joint name="elbow_joint"/>
            <geom class="visual" size="0.05 0.045" pos="0 0 0.0"/>
            <geom class="visual" material="ur_black" size="0.051 0.004" pos="0 0 0.045"/>
            <geom class="visual" size="0.038 0.19" pos="-0.2 0 0.007" quat="0.7071067811865476 0 0.7071067811865476 0"/>
            <geom name="forearm_elbow_collision" class="collision" size="0.05" fromto="0 0 -0.02 0 0 0.1"/>
            <geom name="forearm_collision" class="collision" size="0.04" fromto="-0.06 0 0.007 -0.34 0 0.007"/>

            <geom class="visual" size="0.04 0.05" pos="-0.3922 0 0.02"/>
            <geom name="forearm_wrist_collision" class="collision" size="0.04" fromto="-0.3922 0 -0.01 -0.3922 0 0.05"/>

            <!-- Link 4: DH frame 3 = Tx(a3) in link 3; z is the wrist-1 axis. Carries the wrist-2 motor. -->
            <body name="wrist_1_link" gravcomp="1" pos="-0.3922 0 0">
              <inertial pos="0 -0.01634 0.1315" mass="1.37" diaginertia="0.00219 0.0011 0.00219"/>
              <joint name="wrist_1_joint" class="size1"/>
              <geom class="visual" size="0.04 0.045" pos="0 0 0.1333" quat="0.7071067811865476 0.7071067811865476 0 0"/>
              <geom class="visual" material="ur_black" size="0.041 0.004" pos="0 -0.045 0.1333" quat="0.7071067811865476 0.7071067811865476 0 0"/>
              <geom name="wrist_1_collision" class="collision" size="0.04" fromto="0 0.035 0.1333 0 -0.035 0.1333"/>

              <!-- Link 5: DH frame 4 = Tz(d4) Rx(pi/2) in link 4; z is the wrist-2 axis. Carries the wrist-3 motor. -->
              <body name="wrist_2_link" gravcomp="1" pos="0 0 0.1333" quat="0.7071067811865476 0.7071067811865476 0 0">
                <inertial pos="0 0.01634 0.0979" mass="1.3" diaginertia="0.00208 0.00104 0.00208"/>
                <joint name="wrist_2_joint" class="size1"/>
                <geom class="visual" size="0.04 0.06" pos="0 0.015 0.0997" quat="0.7071067811865476 -0.7071067811865476 0 0"/>
                <geom class="visual" material="ur_black" size="0.041 0.004" pos="0 0.075 0.0997" quat="0.7071067811865476 -0.7071067811865476 0 0"/>
                <geom name="wrist_2_collision" class="collision" size="0.04" fromto="0 -0.035 0.0997 0 0.06 0.0997"/>

                <!-- Link 6: DH frame 5 = Tz(d5) Rx(-pi/2) in link 5; z is the wrist-3 axis. -->
                <body name="wrist_3_link" gravcomp="1" pos="0 0 0.0997" quat="0.7071067811865476 -0.7071067811865476 0 0">
                  <inertial pos="0 0 0.098441" mass="0.365" diaginertia="0.000165 0.000165 0.000256"/>
                  <joint name="wrist_3_joint" class="size1"/>
                  <geom class="visual" material="ur_grey" size="0.032 0.011" pos="0 0 0.0886"/>
                  <geom name="wrist_3_collision" class="collision" type="cylinder" size="0.032 0.011" pos="0 0 0.0886"/>
                  <!-- DH frame 6 = Tz(d6): the tool flange (ur_rtde TCP with zero TCP offset). -->
                  <site name="flange" pos="0 0 0.0996"/>
                  <site name="attachment_site" pos="0 0 0.0996"/>
                  <!-- The TRUS probe (probe.xml) on its clamp, at the attachment site: the nominal (CAD) mount.
                       envs/scene.py re-attaches it with the simulated mount error; delete this frame for the bare arm. -->
                  <frame pos="0 0 0.0996">
                    <attach model="probe" body="mount" prefix="probe/"/>
                  </frame>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="base" body2="shoulder_link"/>
    <exclude body1="base" body2="upper_arm_link"/>
    <exclude body1="wrist_1_link" body2="wrist_3_link"/>
  </contact>

  <actuator>
    <position class="ur5e" name="shoulder_pan" joint="shoulder_pan_joint"/>
    <position class="ur5e" name="shoulder_lift" joint="shoulder_lift_joint"/>
    <position class="ur5e" name="elbow" joint="elbow_joint"/>
    <position class="size1" name="wrist_1" joint="wrist_1_joint"/>
    <position class="size1" name="wrist_2" joint="wrist_2_joint"/>
    <position class="size1" name="wrist_3" joint="wrist_3_joint"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="2.847593 -1.624783 2.009746 -1.955759 -1.570796 -1.864796" ctrl="2.847593 -1.624783 2.009746 -1.955759 -1.570796 -1.864796"/>
  </keyframe>
</mujoco>
