<!--
  Bi-plane TRUS probe with its flange clamp, as a tool for ur5.xml / ur5e.xml (attach at "attachment_site").
  Units: metres, radians, kilograms. The model's world frame is the mounting frame: nominally the tool flange
  (= the TCP with a zero TCP offset). The shaft runs along +z; the linear array looks along +x.
  Site "image" is the image frame at the default CAD pose of RigConfig.cad_image_to_tcp_* (origin at the centre
  of the linear array's element row on the probe face, x lateral along the array, y axial, z elevation).
  envs/scene.py rewrites the "image", "linear_array" and "convex_array" sites from the config.
  Array sites: frame axes = (lateral, normal, elevation) of the array's centre element (mapcal.probe).
-->
<mujoco model="probe">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="probe">
      <default class="probe_visual">
        <geom type="cylinder" contype="0" conaffinity="0" group="2" material="probe_grey"/>
      </default>
      <default class="probe_collision">
        <geom type="capsule" group="3" rgba="0.8 0.2 0.2 0.3"/>
      </default>
      <site group="4" rgba="1 0.5 0 1" size="0.002"/>
    </default>
  </default>

  <asset>
    <material name="probe_grey" rgba="0.85 0.85 0.82 1"/>
    <material name="probe_dark" rgba="0.2 0.2 0.22 1"/>
    <material name="clamp_black" rgba="0.12 0.12 0.12 1"/>
    <material name="array_orange" rgba="0.95 0.55 0.1 1"/>
  </asset>

  <worldbody>
    <body name="mount" childclass="probe" gravcomp="1">
      <!-- Clamp: an adapter plate on the ISO 50 flange and a split block around the shaft. -->
      <inertial pos="0 0 0.03" mass="0.25" diaginertia="0.00015 0.00015 0.0001"/>
      <geom class="probe_visual" material="clamp_black" size="0.0315 0.006" pos="0 0 0.006"/>
      <geom class="probe_visual" type="box" material="clamp_black" size="0.02 0.02 0.02" pos="0 0 0.032"/>
      <geom name="mount_collision" class="probe_collision" type="cylinder" size="0.0315 0.026" pos="0 0 0.026"/>

      <body name="probe" gravcomp="1">
        <!-- Handle, shaft (20 mm diameter) and bi-plane head, all along +z. -->
        <inertial pos="0 0 0.13" mass="0.2" diaginertia="0.0012 0.0012 0.00002"/>
        <geom class="probe_visual" material="probe_dark" size="0.014 0.025" pos="0 0 0.065"/>
        <geom class="probe_visual" size="0.010 0.0625" pos="0 0 0.1525"/>
        <geom name="shaft_collision" class="probe_collision" size="0.0105" fromto="0 0 0.045 0 0 0.19"/>
        <body name="head" gravcomp="1">
          <geom class="probe_visual" size="0.010 0.0275" pos="0 0 0.2425"/>
          <geom class="probe_visual" type="sphere" size="0.010" pos="0 0 0.27"/>
          <!-- Acoustic windows of the two arrays (visual only; envs/scene.py sizes and places them from the config;
               the values here are those of the default config, ProbeConfig()). -->
          <geom name="linear_window" class="probe_visual" type="box" material="array_orange" size="0.019185 0.0004 0.002" pos="0.0096 0 0.22" quat="0.5 -0.5 -0.5 -0.5"/>
          <geom name="convex_window" class="probe_visual" type="box" material="array_orange" size="0.01 0.0004 0.002" pos="0.0076 0 0.22" quat="0 0.7071067811865476 0.7071067811865476 0"/>
          <geom name="head_collision" class="probe_collision" size="0.0105" fromto="0 0 0.19 0 0 0.27"/>
          <!-- CAD image frame: (10, 0, 220) mm, rotation vector -1.2092·(1, 1, 1) rad: x_img = z, y_img = x, z_img = y. -->
          <site name="image" pos="0.010 0 0.220" quat="0.5 -0.5 -0.5 -0.5"/>
          <site name="linear_array" type="box" size="0.019185 0.0002 0.002" pos="0.010 0 0.220" quat="0.5 -0.5 -0.5 -0.5"/>
          <site name="convex_array" pos="0.008 0 0.220" quat="0 0.7071067811865476 0.7071067811865476 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
