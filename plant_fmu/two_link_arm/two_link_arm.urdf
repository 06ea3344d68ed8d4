<?xml version="1.0"?>
<!--
  Planar two-link arm of Lanzon & Richards, "Compliant motion control for non-redundant rigid
  robotic manipulators" (shared/papers/lanzon-richards-compliant-motion.txt, section 6.1):
  two DC motors, one at each joint; link 1 is 300 mm long and weighs 484 g, link 2 is 270 mm
  long and weighs 260 g.

  This file is the only place the arm's kinematic and inertial numbers live. The plant FMU is
  built from it (plant_fmu/urdf_cxx.py generates the pinocchio model), the controller reads it
  with pinocchio's Python URDF parser.

  Frames: joints rotate about +z; every link frame has x along the link, so the arm moves in the
  x-y plane of base_link. Masses are distributed (the paper's controller assumes point masses at
  the link ends; the real arm's are not, section 6.2): each link is an aluminium flat bar plus
  hub, motor and probe, one <link> per part, joined by fixed joints (pinocchio merges them into
  the moving link). Part inertias are about the part's own centre of mass:
    flat bar L x w x t: Izz = m (L^2 + w^2) / 12, Iyy = m (L^2 + t^2) / 12, Ixx = m (w^2 + t^2) / 12
    cylinder radius r, height h along z: Izz = m r^2 / 2, Ixx = Iyy = m (3 r^2 + h^2) / 12
  Joint limits: mechanical stops of the arm; effort = the DC motor's torque limit; dynamics =
  viscous (damping, N.m.s/rad) and Coulomb (friction, N.m) joint friction of motor and gearbox.
  README.md in this folder lists each number with its reasoning.
-->
<robot name="two_link_arm">
  <link name="base_link"/>

  <!-- ==== link 1: 484 g = bar 162 g + shoulder hub 62 g + elbow motor 260 g ==== -->
  <joint name="shoulder" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7453292519943295" upper="1.7453292519943295" effort="3.0" velocity="8.0"/>
    <dynamics damping="0.02" friction="0.03"/>
  </joint>
  <!-- aluminium flat bar 300 x 25 x 8 mm (2700 kg/m3) -->
  <link name="link1">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="0.162"/>
      <inertia ixx="9.3015e-06" ixy="0" ixz="0" iyy="1.2158640e-03" iyz="0" izz="1.2234375e-03"/>
    </inertial>
  </link>
  <!-- shoulder hub and shaft clamp: steel cylinder r 15 mm, h 25 mm -->
  <joint name="link1_hub_mount" type="fixed">
    <parent link="link1"/>
    <child link="link1_hub"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="link1_hub">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.062"/>
      <inertia ixx="6.716667e-06" ixy="0" ixz="0" iyy="6.716667e-06" iyz="0" izz="6.975e-06"/>
    </inertial>
  </link>
  <!-- elbow DC motor with gearbox, potentiometer and tacho: cylinder r 18 mm, h 60 mm -->
  <joint name="elbow_motor_mount" type="fixed">
    <parent link="link1"/>
    <child link="elbow_motor"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
  </joint>
  <link name="elbow_motor">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.26"/>
      <inertia ixx="9.906e-05" ixy="0" ixz="0" iyy="9.906e-05" iyz="0" izz="4.212e-05"/>
    </inertial>
  </link>

  <!-- ==== link 2: 260 g = bar 87.5 g + elbow hub 72.5 g + probe 100 g ==== -->
  <joint name="elbow" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6179938779914944" upper="2.6179938779914944" effort="1.5" velocity="10.0"/>
    <dynamics damping="0.01" friction="0.015"/>
  </joint>
  <!-- aluminium flat bar 270 x 20 x 6 mm -->
  <link name="link2">
    <inertial>
      <origin xyz="0.135 0 0" rpy="0 0 0"/>
      <mass value="0.0875"/>
      <inertia ixx="3.179167e-06" ixy="0" ixz="0" iyy="5.318125e-04" iyz="0" izz="5.344792e-04"/>
    </inertial>
  </link>
  <!-- elbow hub and shaft clamp: cylinder r 15 mm, h 25 mm -->
  <joint name="link2_hub_mount" type="fixed">
    <parent link="link2"/>
    <child link="link2_hub"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="link2_hub">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.0725"/>
      <inertia ixx="7.854167e-06" ixy="0" ixz="0" iyy="7.854167e-06" iyz="0" izz="8.15625e-06"/>
    </inertial>
  </link>
  <!-- contact probe at the tip (the end-effector point): ball-tipped stylus in an aluminium
       block, cylinder r 12 mm, h 40 mm; its frame origin is the contact point -->
  <joint name="probe_mount" type="fixed">
    <parent link="link2"/>
    <child link="end_effector"/>
    <origin xyz="0.27 0 0" rpy="0 0 0"/>
  </joint>
  <link name="end_effector">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="1.6933333e-05" ixy="0" ixz="0" iyy="1.6933333e-05" iyz="0" izz="7.2e-06"/>
    </inertial>
  </link>
</robot>
