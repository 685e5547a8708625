<?xml version="1.0"?>
<!-- KUKA KR 210 R3100-2 (KR QUANTEC, 210 kg payload, 3100 mm reach by its designation),
     written for robomill from the figures published by ROS-Industrial (repository
     ros-industrial/kuka_experimental, kuka_kr210_support/urdf/kr210_r3100-2_macro.xacro, and
     its OPW parameter file a1 = 0.33, a2 = -0.115, c1 = 0.645, c2 = 1.35, c3 = 1.42,
     c4 = 0.24 m). Lengths m, angles rad (degrees as written there, converted), speeds rad/s.
     No inertials. -->
<robot name="kuka_kr210_r3100_2">
  <link name="base_link"/>
  <link name="link_1"/>
  <link name="link_2"/>
  <link name="link_3"/>
  <link name="link_4"/>
  <link name="link_5"/>
  <link name="link_6"/>
  <link name="flange"/>
  <joint name="joint_a1" type="revolute">
    <parent link="base_link"/><child link="link_1"/>
    <origin xyz="0 0 0.645" rpy="0 0 0"/><axis xyz="0 0 -1"/>
    <limit lower="-3.2288591161895095" upper="3.2288591161895095" effort="0" velocity="1.8325957145940461"/>
  </joint>
  <joint name="joint_a2" type="revolute">
    <parent link="link_1"/><child link="link_2"/>
    <origin xyz="0.33 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.443460952792061" upper="-0.08726646259971647" effort="0" velocity="1.6406094968746698"/>
  </joint>
  <joint name="join