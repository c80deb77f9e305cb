<?xml version="1.0"?>
<!--
  A 7-DOF arm with the kinematics of the KUKA LBR iiwa 14 R820, written for this
  project (clearance): nothing here is taken from another project's files.

  Kinematics (the manufacturer's published figures): shoulder (axis A2) 0.36 m
  above the base's mounting face, elbow (A4) 0.42 m above the shoulder, wrist (A6)
  0.40 m above the elbow, flange 0.126 m above the wrist, all on one line when
  every joint is at zero (the arm straight up). The rolling axes A1, A3, A5, A7
  sit between them; where exactly along the arm's line is our choice (it does not
  change the kinematics). Every link frame is parallel to the base frame at q = 0;
  A1, A3, A5, A7 turn about z, A2 and A6 about +y, A4 about -y.

  Joint limits: position +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg;
  velocity 85, 85, 100, 75, 130, 135, 135 deg/s; torque 320, 320, 176, 176, 110,
  40, 40 N m (the published figures of the iiwa 14 R820), in radians here.

  Collision geometry: our own primitives, cylinders along each link and spheres
  at the joint housings (about the size of the real arm's, 0.13-0.17 m across),
  and a plain cylindrical tool, 0.10 m long, on the flange. The tool centre point
  is the tool's tip: link iiwa_tool, offset (0, 0, 0.10) m.
-->
<robot name="iiwa14">

  <link name="iiwa_link_0">
    <collision><origin xyz="0 0 0.075"/><geometry><cylinder radius="0.105" length="0.15"/></geometry></collision>
  </link>

  <joint name="iiwa_joint_1" type="revolute">
    <parent link="iiwa_link_0"/><child link="iiwa_link_1"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" velocity="1.48352986420" effort="320"/>
  </joint>
  <link name="iiwa_link_1">
    <collision><origin xyz="0 0 0.065"/><geometry><cylinder radius="0.08" length="0.13"/></geometry></collision>
  </link>

  <joint name="iiwa_joint_2" type="revolute">
    <parent link="iiwa_link_1"/><child link="iiwa_link_2"/>
    <origin xyz="0 0 0.21" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.09439510239" upper="2.09439510239" velocity="1.48352986420" effort="320"/>
  </joint>
  <link name="iiwa_link_2">
    <collision><origin xyz="0 0 0"/><geometry><sphere radius="0.085"/></geometry></collision>
    <collision><origin xyz="0 0 0.12"/><geometry><cylinder radius="0.07" length="0.12"/></geometry></collision>
  </link>

  <joint name="iiwa_joint_3" type="revolute">
    <parent link="iiwa_link_2"/><child link="iiwa_link_3"/>
    <origin xyz="0 0 0.21" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" velocity="1.74532925199" effort="176"/>
  </joint>
  <link name="iiwa_link_3">
    <collision><origin xyz="0 0 0.075"/><geometry><cylinder radius="0.07" length="0.13"/></geometry></collision>
    <collision><origin xyz="0 0 0.21"/><geometry><sphere radius="0.08"/></geometry></collision>
  </link>

  <joint name="iiwa_joint_4" type="revolute">
    <parent link="iiwa_link_3"/><child link="iiwa_link_4"/>
    <origin xyz="0 0 0.21" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-2.09439510239" upper="2.09439510239" velocity="1.30899693899" effort="176"/>
  </joint>
  <link name="iiwa_link_4">
    <collision><origin xyz="0 0 0.10"/><geometry><cylinder radius="0.065" length="0.12"/></geometry></collision>
  </link>

  <joint name="iiwa_joint_5" type="revolute">
    <parent link="iiwa_link_4"/><child link="iiwa_link_5"/>
    <origin xyz="0 0 0.20" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" velocity="2.26892802759" effort="110"/>
  </joint>
  <link name="iiwa_link_5">
    <collision><origin xyz="0 0 0.065"/><geometry><cylinder radius="0.06" length="0.11"/></geometry></collision>
  </link>

  <joint name="iiwa_joint_6" type="revolute">
    <parent link="iiwa_link_5"/><child link="iiwa_link_6"/>
    <origin xyz="0 0 0.20" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.09439510239" upper="2.09439510239" velocity="2.35619449019" effort="40"/>
  </joint>
  <link name="iiwa_link_6">
    <collision><origin xyz="0 0 0"/><geometry><sphere radius="0.07"/></geometry></collision>
  </link>

  <joint name="iiwa_joint_7" type="revolute">
    <parent link="iiwa_link_6"/><child link="iiwa_link_7"/>
    <origin xyz="0 0 0.06" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.05432619099" upper="3.05432619099" velocity="2.35619449019" effort="40"/>
  </joint>
  <link name="iiwa_link_7">
    <collision><origin xyz="0 0 0.039"/><geometry><cylinder radius="0.05" length="0.054"/></geometry></collision>
  </link>

  <!-- the flange (the tool's mounting face), 0.126 m above the wrist -->
  <joint name="iiwa_joint_flange" type="fixed">
    <parent link="iiwa_link_7"/><child link="iiwa_link_ee"/>
    <origin xyz="0 0 0.066" rpy="0 0 0"/>
  </joint>
  <link name="iiwa_link_ee"/>

  <joint name="iiwa_joint_tool" type="fixed">
    <parent link="iiwa_link_ee"/><child link="iiwa_tool"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="iiwa_tool">
    <collision><origin xyz="0 0 0.05"/><geometry><cylinder radius="0.025" length="0.10"/></geometry></collision>
  </link>
</robot>
