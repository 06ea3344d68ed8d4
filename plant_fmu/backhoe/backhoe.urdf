<?xml version="1.0"?>
<!--
  Backhoe of a 3.5 t mini excavator: boom, stick and bucket in one vertical plane (Salcudean et
  al., shared/papers/salcudean-excavator-impedance.txt, section 4; the numbers are those of
  issue 15, README.md in this folder gives each one's source).

  This file is the only place the backhoe's kinematic and inertial numbers live. The plant FMU is
  built from it (plant_fmu/urdf_cxx.py generates the pinocchio model), the controller reads it
  with pinocchio's Python URDF parser.

  Frames: base_link is the upper structure (swing frame), origin on the ground below the swing
  axis, x forward, z up (gravity -z, pinocchio's default). The arm moves in the x-z plane. Every
  joint turns about -y, so a positive angle lifts a link's x axis towards +z. Each link frame has
  its origin at the link's pivot and x along the line to the next pivot (boom: boom foot -> stick
  pin; stick: stick pin -> bucket pin; bucket: bucket pin -> tip). Joint angles are relative:
  boom_pivot from base x, stick_pivot from the boom line, bucket_pivot from the stick line.
  bucket_tip is the tooth tip, the point the task-space controller and the ground act on.

  Inertias: each link as a uniform box about its centre of mass (boom 2.5 x 0.22 x 0.32 m,
  stick 1.8 x 0.16 x 0.22 m, bucket 0.65 x 0.60 x 0.45 m):
    Ixx = m (Ly^2 + Lz^2) / 12, Iyy = m (Lx^2 + Lz^2) / 12, Izz = m (Lx^2 + Ly^2) / 12.
  Cylinder and pin masses are lumped into the links.
  Joint limits: the range the hydraulic cylinders' strokes allow through their pin triangles
  (plant.toml); the FMU enforces them by the cylinders' end stops, not here. effort: the largest
  torque the cylinder gives at 200 bar (bore area x 20 MPa x largest moment arm); velocity: a
  nominal figure.
-->
<robot name="backhoe">
  <link name="base_link"/>

  <!-- boom foot 0.40 m ahead of the swing axis, 0.95 m above the ground -->
  <joint name="boom_pivot" type="revolute">
    <parent link="base_link"/>
    <child link="boom"/>
    <origin xyz="0.40 0 0.95" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.91" upper="1.05" effort="64000" velocity="1.0"/>
  </joint>
  <link name="boom">
    <inertial>
      <origin xyz="1.20 0 0.05" rpy="0 0 0"/>
      <mass value="180"/>
      <inertia ixx="2.262" ixy="0" ixz="0" iyy="95.286" iyz="0" izz="94.476"/>
    </inertial>
  </link>

  <joint name="stick_pivot" type="revolute">
    <parent link="boom"/>
    <child link="stick"/>
    <origin xyz="2.50 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.60" upper="-0.60" effort="45000" velocity="1.5"/>
  </joint>
  <link name="stick">
    <inertial>
      <origin xyz="0.55 0 0.03" rpy="0 0 0"/>
      <mass value="90"/>
      <inertia ixx="0.555" ixy="0" ixz="0" iyy="24.663" iyz="0" izz="24.492"/>
    </inertial>
  </link>

  <joint name="bucket_pivot" type="revolute">
    <parent link="stick"/>
    <child link="bucket"/>
    <origin xyz="1.40 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-1.69" upper="0.11" effort="29000" velocity="2.0"/>
  </joint>
  <link name="bucket">
    <inertial>
      <origin xyz="0.30 0 0.10" rpy="0 0 0"/>
      <mass value="70"/>
      <inertia ixx="3.28125" ixy="0" ixz="0" iyy="3.645833" iyz="0" izz="4.564583"/>
    </inertial>
  </link>

  <!-- the tooth tip, 0.65 m from the bucket pin -->
  <joint name="bucket_tip_mount" type="fixed">
    <parent link="bucket"/>
    <child link="bucket_tip"/>
    <origin xyz="0.65 0 0" rpy="0 0 0"/>
  </joint>
  <link name="bucket_tip"/>
</robot>
