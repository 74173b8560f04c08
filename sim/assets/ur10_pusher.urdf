<?xml version="1.0"?>
<robot name="ur10_pusher">
  <link name="base_link">
    <inertial><origin xyz="0.000000 0.000000 0.030000"/><mass value="4.0"/><inertia ixx="0.0128" ixy="0" ixz="0" iyy="0.0128" iyz="0" izz="0.0128"/></inertial>
    <visual><origin xyz="0.000000 0 0.020000" rpy="0 0.000000 0"/><geometry><cylinder radius="0.08" length="0.040000"/></geometry><material name="grey"><color rgba="0.6 0.6 0.65 1"/></material></visual>
  </link>
  <joint name="shoulder_pan_joint" type="revolute"><parent link="base_link"/><child link="link_1"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185" upper="6.283185" effort="330.0" velocity="2.094395"/></joint>
  <link name="link_1">
    <inertial><origin xyz="0.000000 0.000000 0.063650"/><mass value="7.1"/><inertia ixx="0.0199687" ixy="0" ixz="0" iyy="0.0199687" iyz="0" izz="0.0199687"/></inertial>
    <visual><origin xyz="0.000000 0 0.063650" rpy="0 0.000000 0"/><geometry><cylinder radius="0.075" length="0.127300"/></geometry><material name="grey"><color rgba="0.6 0.6 0.65 1"/></material></visual>
  </link>
  <joint name="shoulder_lift_joint" type="revolute"><parent link="link_1"/><child link="link_2"/><origin xyz="0.000000 0 0.127300" rpy="1.570796327 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185" upper="6.283185" effort="330.0" velocity="2.094395"/></joint>
  <link name="link_2">
    <inertial><origin xyz="-0.306000 0.000000 0.000000"/><mass value="12.7"/><inertia ixx="0.02286" ixy="0" ixz="0" iyy="0.02286" iyz="0" izz="0.02286"/></inertial>
    <visual><origin xyz="-0.306000 0 0.000000" rpy="0 -1.570796 0"/><geometry><cylinder radius="0.06" length="0.612000"/></geometry><material name="grey"><color rgba="0.6 0.6 0.65 1"/></material></visual>
  </link>
  <joint name="elbow_joint" type="revolute"><parent link="link_2"/><child link="link_3"/><origin xyz="-0.612000 0 0.000000" rpy="0.000000000 0 0"/><axis xyz="0 0 1"/><limit lower="-3.141593" upper="3.141593" effort="150.0" velocity="3.141593"/></joint>
  <link name="link_3">
    <inertial><origin xyz="-0.286150 0.000000 0.000000"/><mass value="4.27"/><inertia ixx="0.0053375" ixy="0" ixz="0" iyy="0.0053375" iyz="0" izz="0.0053375"/></inertial>
    <visual><origin xyz="-0.286150 0 0.000000" rpy="0 -1.570796 0"/><geometry><cylinder radius="0.05" length="0.572300"/></geometry><material name="grey"><color rgba="0.6 0.6 0.65 1"/></material></visual>
  </link>
  <joint name="wrist_1_joint" type="revolute"><parent link="link_3"/><child link="link_4"/><origin xyz="-0.572300 0 0.000000" rpy="0.000000000 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185" upper="6.283185" effort="56.0" velocity="3.141593"/></joint>
  <link name="link_4">
    <inertial><origin xyz="0.000000 0.000000 0.081971"/><mass value="2.0"/><inertia ixx="0.002025" ixy="0" ixz="0" iyy="0.002025" iyz="0" izz="0.002025"/></inertial>
    <visual><origin xyz="0.000000 0 0.081971" rpy="0 0.000000 0"/><geometry><cylinder radius="0.045" length="0.163941"/></geometry><material name="grey"><color rgba="0.6 0.6 0.65 1"/></material></visual>
  </link>
  <joint name="wrist_2_joint" type="revolute"><parent link="link_4"/><child link="link_5"/><origin xyz="0.000000 0 0.163941" rpy="1.570796327 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185" upper="6.283185" effort="56.0" velocity="3.141593"/></joint>
  <link name="link_5">
    <inertial><origin xyz="0.000000 0.000000 0.057850"/><mass value="2.0"/><inertia ixx="0.002025" ixy="0" ixz="0" iyy="0.002025" iyz="0" izz="0.002025"/></inertial>
    <visual><origin xyz="0.000000 0 0.057850" rpy="0 0.000000 0"/><geometry><cylinder radius="0.045" length="0.115700"/></geometry><material name="grey"><color rgba="0.6 0.6 0.65 1"/></material></visual>
  </link>
  <joint name="wrist_3_joint" type="revolute"><parent link="link_5"/><child link="link_6"/><origin xyz="0.000000 0 0.115700" rpy="-1.570796327 0 0"/><axis xyz="0 0 1"/><limit lower="-6.283185" upper="6.283185" effort="56.0" velocity="3.141593"/></joint>
  <link name="link_6">
    <inertial><origin xyz="0.000000 0.000000 0.046100"/><mass value="0.365"/><inertia ixx="0.000369562" ixy="0" ixz="0" iyy="0.000369562" iyz="0" izz="0.000369562"/></inertial>
    <visual><origin xyz="0.000000 0 0.046100" rpy="0 0.000000 0"/><geometry><cylinder radius="0.045" length="0.092200"/></geometry><material name="grey"><color rgba="0.6 0.6 0.65 1"/></material></visual>
  </link>
  <joint name="flange_joint" type="fixed"><parent link="link_6"/><child link="pusher"/><origin xyz="0 0 0.092200"/></joint>
  <link name="pusher">
    <inertial><origin xyz="0.000000 0.000000 0.080000"/><mass value="0.3"/><inertia ixx="0.000375" ixy="0" ixz="0" iyy="0.000375" iyz="0" izz="0.000375"/></inertial>
    <visual><origin xyz="0 0 0.08"/><geometry><cylinder radius="0.05" length="0.16"/></geometry><material name="orange"><color rgba="0.95 0.5 0.1 1"/></material></visual>
    <collision><origin xyz="0 0 0.08"/><geometry><cylinder radius="0.05" length="0.16"/></geometry></collision>
  </link>
  <joint name="tool_joint" type="fixed"><parent link="pusher"/><child link="tool_point"/><origin xyz="0 0 0.16"/></joint>
  <link name="tool_point">
    <inertial><origin xyz="0.000000 0.000000 0.000000"/><mass value="0.001"/><inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="1e-05"/></inertial>
  </link>
</robot>
