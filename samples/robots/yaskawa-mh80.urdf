<?xml version="1.0"?>
<!-- Yaskawa Motoman MH80 (80 kg payload, the robot of the closed-loop flank-milling paper):
     AN ESTIMATE. No public MH80 description was found; these are the kinematics of the
     MH50 published by ROS-Industrial (repository ros-industrial/motoman,
     motoman_mh50_support/urdf/mh50_macro.xacro: shoulder 0.540 m high and 0.145 m ahead,
     upper arm 0.870 m, forearm 1.025 m at a 0.210 m offset, flange 0.175 m; axis ranges
     and speeds as written there), the arm of the same size class (about 2.06 m reach)
     that Yaskawa builds the 80 kg variant on. Written for robomill from those figures.
     Lengths m, angles rad, speeds rad/s. No inertials (see yaskawa-mh80.toml). -->
<robot name="yaskawa_mh80">
  <link name="base_link"/>
  <link name="link_1_s"/>
  <link name="link_2_l"/>
  <link name="link_3_u"/>
  <link name="link_4_r"/>
  <link name="link_5_b"/>
  <link name="link_6_t"/>
  <link name="flange"/>
  <joint name="joint_1_s" type="revolute">
    <parent link="base_link"/><child link="link_1_s"/>
    <origin xyz="0 0 0.540" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.14159" upper="3.14159" effort="0" velocity="3.141"/>
  </joint>
  <joint name="joint_2_l" type="revolute">
    <parent link="link_1_s"/><child link="link_2_l"/>
    <origin xyz="0.145 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.57079" upper="2.35619" effort="0" velocity="3.103"/>
  </joint>
  <joint name="joint_3_u" type="revolute">
    <parent link="link_2_l"/><child link="link_3_u"/>
    <origin xyz="0 0 0.870" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-1.39626" upper="3.59538" effort="0" velocity="3.106"/>
  </joint>
  <joint name="joint_4_r" type="revolute">
    <parent link="link_3_u"/><child link="link_4_r"/>
    <origin xyz="1.025 0 0.210" rpy="0 0 0"/><axis xyz="-1 0 0"/>
    <limit lower="-6.28319" upper="6.28319" effort="0" velocity="4.363"/>
  </joint>
  <joint name="joint_5_b" type="revolute">
    <parent link="link_4_r"/><child link="link_5_b"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-2.18167" upper="2.18167" effort="0" velocity="4.363"/>
  </joint>
  <joint name="joint_6_t" type="revolute">
    <parent link="link_5_b"/><child link="link_6_t"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="-1 0 0"/>
    <limit lower="-6.2831" upper="6.2831" effort="0" velocity="6.283"/>
  </joint>
  <!-- z out of the flange (REP-103 tool0, as the xacro's joint_6_t-tool0). -->
  <joint name="joint_6_t_flange" type="fixed">
    <parent link="link_6_t"/><child link="flange"/>
    <origin xyz="0.175 0 0" rpy="3.141592653589793 -1.5707963267948966 0"/>
  </joint>
</robot>
