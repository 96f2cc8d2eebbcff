<?xml version="1.0"?>
<robot name="puma560_target">
  <link name="base">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="50" />
      <inertia ixx="0.5" iyy="0.5" izz="0.5" ixy="0" ixz="0" iyz="0" />
    </inertial>
    <visual>
      <origin xyz="0 0 0.336" rpy="0 0 0" />
      <geometry>
        <cylinder radius="0.1" length="0.672" />
      </geometry>
      <material name="base_color">
        <color rgba="0.6 0.6 0.65 1" />
      </material>
    </visual>
  </link>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="5" />
      <inertia ixx="0.05" iyy="0.05" izz="0.05" ixy="0" ixz="0" iyz="0" />
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <geometry>
        <box size="0.06 0.06 0.0500" />
      </geometry>
      <material name="link1_color">
        <color rgba="0.6 0.6 0.65 1" />
      </material>
    </visual>
  </link>
  <joint name="j1" type="revolute">
    <origin xyz="0 0 0.672" rpy="0 0 0" />
    <parent link="base" />
    <child link="link1" />
    <axis xyz="0 0 1" />
    <limit lower="-2.7925268" upper="2.7925268" effort="500" velocity="2.0943951" />
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="17.4" />
      <inertia ixx="0.174" iyy="0.174" izz="0.174" ixy="0" ixz="0" iyz="0" />
    </inertial>
    <visual>
      <origin xyz="0.2159 0 0" rpy="0 0 0" />
      <geometry>
        <box size="0.06 0.06 0.4318" />
      </geometry>
      <material name="link2_color">
        <color rgba="0.6 0.6 0.65 1" />
      </material>
    </visual>
  </link>
  <joint name="j2" type="revolute">
    <origin xyz="0 0 0" rpy="1.57079633 0 0" />
    <parent link="link1" />
    <child link="link2" />
    <axis xyz="0 0 1" />
    <limit lower="-0.785398163" upper="3.92699082" effort="500" velocity="2.0943951" />
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="4.8" />
      <inertia ixx="0.048" iyy="0.048" izz="0.048" ixy="0" ixz="0" iyz="0" />
    </inertial>
    <visual>
      <origin xyz="0.01015 0 0.075025" rpy="0 0 0" />
      <geometry>
        <box size="0.06 0.06 0.1500" />
      </geometry>
      <material name="link3_color">
        <color rgba="0.6 0.6 0.65 1" />
      </material>
    </visual>
  </link>
  <joint name="j3" type="revolute">
    <origin xyz="0.4318 0 0" rpy="0 0 0" />
    <parent link="link2" />
    <child link="link3" />
    <axis xyz="0 0 1" />
    <limit lower="-3.92699082" upper="0.785398163" effort="500" velocity="2.61799388" />
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="0.82" />
      <inertia ixx="0.0082" iyy="0.0082" izz="0.0082" ixy="0" ixz="0" iyz="0" />
    </inertial>
    <visual>
      <origin xyz="0 0 0.2159" rpy="0 0 0" />
      <geometry>
        <box size="0.06 0.06 0.4318" />
      </geometry>
      <material name="link4_color">
        <color rgba="0.6 0.6 0.65 1" />
      </material>
    </visual>
  </link>
  <joint name="j4" type="revolute">
    <origin xyz="0.0203 0 0.15005" rpy="-1.57079633 0 0" />
    <parent link="link3" />
    <child link="link4" />
    <axis xyz="0 0 1" />
    <limit lower="-1.91986218" upper="2.96705973" effort="500" velocity="5.23598776" />
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="0.34" />
      <inertia ixx="0.0034" iyy="0.0034" izz="0.0034" ixy="0" ixz="0" iyz="0" />
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <geometry>
        <box size="0.06 0.06 0.0500" />
      </geometry>
      <material name="link5_color">
        <color rgba="0.6 0.6 0.65 1" />
      </material>
    </visual>
  </link>
  <joint name="j5" type="revolute">
    <origin xyz="0 0 0.4318" rpy="1.57079633 0 0" />
    <parent link="link4" />
    <child link="link5" />
    <axis xyz="0 0 1" />
    <limit lower="-1.74532925" upper="1.74532925" effort="500" velocity="5.23598776" />
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="0.09" />
      <inertia ixx="0.0009" iyy="0.0009" izz="0.0009" ixy="0" ixz="0" iyz="0" />
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <geometry>
        <box size="0.06 0.06 0.0500" />
      </geometry>
      <material name="link6_color">
        <color rgba="0.6 0.6 0.65 1" />
      </material>
    </visual>
  </link>
  <joint name="j6" type="revolute">
    <origin xyz="0 0 0" rpy="-1.57079633 0 0" />
    <parent link="link5" />
    <child link="link6" />
    <axis xyz="0 0 1" />
    <limit lower="-4.64257581" upper="4.64257581" effort="500" velocity="5.23598776" />
  </joint>
  <link name="flange">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="0.05" />
      <inertia ixx="0.0005" iyy="0.0005" izz="0.0005" ixy="0" ixz="0" iyz="0" />
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <geometry>
        <cylinder radius="0.03" length="0.01" />
      </geometry>
      <material name="flange_color">
        <color rgba="0.6 0.6 0.65 1" />
      </material>
    </visual>
  </link>
  <joint name="flange_fixed" type="fixed">
    <origin xyz="0 0 0.0563" rpy="0 0 0" />
    <parent link="link6" />
    <child link="flange" />
  </joint>
  <link name="target">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <mass value="0.05" />
      <inertia ixx="0.0005" iyy="0.0005" izz="0.0005" ixy="0" ixz="0" iyz="0" />
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0" />
      <geometry>
        <box size="0.04 0.04 0.002" />
      </geometry>
      <material name="target_color">
        <color rgba="0.9 0.9 0.9 1" />
      </material>
    </visual>
  </link>
  <joint name="target_fixed" type="fixed">
    <origin xyz="0 0 0.005" rpy="0 0 0" />
    <parent link="flange" />
    <child link="target" />
  </joint>
</robot>
