<?xml version="1.0"?>
<robot name="sewtwin_head">
  <material name="orange">
    <color rgba="1.0 0.45 0.05 1" />
  </material>
  <material name="grey">
    <color rgba="0.35 0.35 0.38 1" />
  </material>
  <material name="steel">
    <color rgba="0.75 0.75 0.78 1" />
  </material>
  <material name="blue">
    <color rgba="0.15 0.3 0.7 1" />
  </material>
  <material name="fabric">
    <color rgba="0.85 0.8 0.65 1" />
  </material>
  <material name="wood">
    <color rgba="0.55 0.4 0.25 1" />
  </material>
  <material name="dark">
    <color rgba="0.1 0.1 0.1 1" />
  </material>
  <link name="head_mount">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="0.01" />
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06" />
    </inertial>
  </link>
  <joint name="needle_joint" type="fixed">
    <parent link="head_mount" />
    <child link="needle" />
    <origin xyz="0.0 0.0 0.2" rpy="0.0 0.0 0.0" />
  </joint>
  <link name="needle">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="0.01" />
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06" />
    </inertial>
    <visual>
      <origin xyz="0.0 -0.004 0.0" rpy="1.5707963267948966 0.0 0.0" />
      <geometry>
        <cylinder radius="0.0008" length="0.016" />
      </geometry>
      <material name="steel" />
    </visual>
    <collision>
      <origin xyz="0.0 -0.004 0.0" rpy="1.5707963267948966 0.0 0.0" />
      <geometry>
        <cylinder radius="0.0008" length="0.016" />
      </geometry>
    </collision>
  </link>
  <joint name="head_joint" type="fixed">
    <parent link="needle" />
    <child link="head" />
    <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
  </joint>
  <link name="head">
    <inertial>
      <origin xyz="0.0 -0.0025 -0.12" rpy="0.0 0.0 0.0" />
      <mass value="3.5" />
      <inertia ixx="0.010098958333333333" ixy="0" ixz="0" iyy="0.008516666666666667" iyz="0" izz="0.003682291666666667" />
    </inertial>
    <visual>
      <origin xyz="0.0 -0.0025 -0.12" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.06 0.095 0.16" />
      </geometry>
      <material name="blue" />
    </visual>
    <collision>
      <origin xyz="0.0 -0.0025 -0.12" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.06 0.095 0.16" />
      </geometry>
    </collision>
    <visual>
      <origin xyz="0.0 -0.029 -0.023" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.05 0.042 0.034" />
      </geometry>
      <material name="blue" />
    </visual>
    <collision>
      <origin xyz="0.0 -0.029 -0.023" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.05 0.042 0.034" />
      </geometry>
    </collision>
    <visual>
      <origin xyz="0.0 0.0265 -0.023" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.05 0.037 0.034" />
      </geometry>
      <material name="blue" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0265 -0.023" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.05 0.037 0.034" />
      </geometry>
    </collision>
  </link>
</robot>
