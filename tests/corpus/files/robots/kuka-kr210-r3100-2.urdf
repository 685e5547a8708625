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
  <joint name="joint_a3" type="revolute">
    <parent link="link_2"/><child link="link_3"/>
    <origin xyz="1.35 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0943951023931953" upper="2.9321531433504737" effort="0" velocity="1.7453292519943295"/>
  </joint>
  <joint name="joint_a4" type="revolute">
    <parent link="link_3"/><child link="link_4"/>
    <origin xyz="1.42 0 0.115" rpy="0 0 0"/><axis xyz="-1 0 0"/>
    <limit lower="-6.1086523819801535" upper="6.1086523819801535" effort="0" velocity="2.3736477827122884"/>
  </joint>
  <joint name="joint_a5" type="revolute">
    <parent link="link_4"/><child link="link_5"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.1380283336930535" upper="2.1380283336930535" effort="0" velocity="2.251474735072685"/>
  </joint>
  <joint name="joint_a6" type="revolute">
    <parent link="link_5"/><child link="link_6"/>
    <origin xyz="0.24 0 0" rpy="0 0 0"/><axis xyz="-1 0 0"/>
    <limit lower="-6.1086523819801535" upper="6.1086523819801535" effort="0" velocity="3.595378259108319"/>
  </joint>
  <!-- z out of the flange (REP-103 tool0). -->
  <joint name="joint_a6_flange" type="fixed">
    <parent link="link_6"/><child link="flange"/>
    <origin xyz="0 0 0" rpy="0 1.5707963267948966 0"/>
  </joint>
</robot>
