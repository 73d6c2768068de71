<!--
  mapcal's simulated rig, menagerie style: the UR5 (ur5.xml, which carries the TRUS probe of probe.xml at its
  attachment site) on its mounting plate, a glass water tank and the PZT element on a post in it, lights and
  three cameras ("rig", "tank", "side"). MuJoCo opens it as it is: MjModel.from_xml_path, or the viewer
  (python -m mujoco.viewer, its mjcf option set to this file; the command is in this folder's README.md).
  Units: metres, radians. The world frame IS the controller's Base frame (see README.md).

  This file is the default rig (RigConfig's defaults, the probe at its CAD pose). envs/scene.py loads it and
  changes only what a config or a seed sets: the mount error (the probe's pose on the flange), the element's
  position and axis (stand, post, holder, disc, site and the "tank" camera that looks at it), the tank's size,
  wall and water level, the arm (ur5e.xml for robot = "ur5e") and the home keyframe. tests/test_scene.py checks
  that the composed default rig and this file compile to the same bodies, geoms and sites.
  Element geometry: the disc (r 0.5 mm) faces element_axis = -x at element_m = (0.50, 0, 0.12); its holder
  (r 3 mm, 8 mm long) sits 4.2 mm behind it on a post (r = post_radius_m) from the tank floor.
-->
<mujoco model="mapcal_rig">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic"/>

  <visual>
    <global offwidth="1600" offheight="1200"/>
    <quality shadowsize="4096"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.5 0.5 0.5"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.34 0.36" rgb2="0.26 0.28 0.3" width="512" height="512"/>
    <material name="table" texture="grid" texrepeat="8 8" reflectance="0.05"/>
    <material name="glass" specular="0.8" shininess="0.9" rgba="0.75 0.85 0.95 0.22"/>
    <material name="water" rgba="0.25 0.5 0.85 0.28"/>
    <material name="steel" specular="0.6" rgba="0.6 0.6 0.62 1"/>
    <material name="pzt" rgba="0.9 0.7 0.2 1"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.42 0.5 0.6" rgb2="0.08 0.09 0.11" width="512" height="3072"/>
    <model name="ur5" file="ur5.xml"/>
  </asset>

  <worldbody>
    <light name="key" directional="false" castshadow="true" pos="0.6 -0.8 1.8" dir="-0.2 0.5 -1" diffuse="0.7 0.7 0.7"/>
    <light name="fill" castshadow="false" pos="-0.5 0.8 1.5" dir="0.3 -0.4 -1" diffuse="0.3 0.3 0.3"/>
    <!-- The table's top is the underside of the mounting plate; the Base frame is the plate's top face, z = 0. -->
    <geom name="table" type="plane" size="1.5 1.5 0.05" material="table" pos="0 0 -0.01"/>
    <geom name="robot_plate" type="cylinder" contype="0" conaffinity="0" size="0.1 0.005" material="steel" pos="0 0 -0.005"/>

    <!-- Tank: inner 0.40 x 0.40 x 0.30 m, 10 mm glass walls, its floor's top face at the body origin
         (tank_floor_centre_m); walls from the floor's underside to the rim; water 0.27 m deep. -->
    <body name="tank" pos="0.48 0 0">
      <geom name="tank_floor" type="box" group="1" size="0.21000000000000002 0.21000000000000002 0.005" material="glass" pos="0 0 -0.005"/>
      <geom name="tank_wall_px" type="box" group="1" size="0.005 0.21000000000000002 0.155" material="glass" pos="0.20500000000000002 0 0.145"/>
      <geom name="tank_wall_nx" type="box" group="1" size="0.005 0.21000000000000002 0.155" material="glass" pos="-0.20500000000000002 0 0.145"/>
      <geom name="tank_wall_py" type="box" group="1" size="0.2 0.005 0.155" material="glass" pos="0 0.20500000000000002 0.145"/>
      <geom name="tank_wall_ny" type="box" group="1" size="0.2 0.005 0.155" material="glass" pos="0 -0.20500000000000002 0.145"/>
      <geom name="water" type="box" contype="0" conaffinity="0" group="1" size="0.2 0.2 0.135" material="water" pos="0 0 0.135"/>
    </body>

    <!-- The PZT element on its post; the site "element" is the disc's centre, its z axis the disc's normal. -->
    <body name="element_stand" pos="0.5042 0 0">
      <geom name="post" type="cylinder" size="0.004 0.05925" material="steel" pos="0 0 0.05925"/>
      <geom name="post_foot" type="cylinder" size="0.012 0.002" material="steel" pos="0 0 0.002"/>
      <geom name="element_holder" type="cylinder" size="0.003 0.004" material="steel" pos="0 0 0.12" quat="0.7071067811865477 0 -0.7071067811865475 0"/>
      <geom name="element_disc" type="cylinder" size="0.0005 0.0001" material="pzt" pos="-0.004099999999999981 0 0.12" quat="0.7071067811865477 0 -0.7071067811865475 0"/>
      <site name="element" group="4" pos="-0.0041999999999999815 0 0.12" quat="0.7071067811865477 0 -0.7071067811865475 0" size="0.001" rgba="1 0 0 1"/>
    </body>

    <!-- Cameras: the whole rig (looking at (0.3, 0, 0.2)); the probe head and the element through the tank wall
         (looking 15 mm in front of the element); a side view along +y. -->
    <camera name="rig" fovy="42" pos="1.25 -0.95 0.78" xyaxes="0.7071067811865475 0.7071067811865475 -0 -0.2802619223512444 0.2802619223512444 0.9180994008058005"/>
    <camera name="tank" fovy="30" pos="0.5549999999999999 -0.25 0.18" xyaxes="0.9629640197141818 0.26962992551997067 -0 -0.06071418474181125 0.2168363740778975 0.9743181075233527"/>
    <camera name="side" fovy="45" pos="0.35 -1.6 0.45" xyaxes="1 0 -0 0 0.09334070869305827 0.9956342260592881"/>

    <!-- The arm (and, through ur5.xml, the probe); names as envs/scene.py composes them: ur5/..., ur5/probe/... -->
    <attach model="ur5" body="base" prefix="ur5/"/>
  </worldbody>
</mujoco>
