<?xml version="1.0"?>
<robot name="sewtwin_arm">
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
  <link name="base_link">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="25.0" />
      <inertia ixx="0.15895833333333334" ixy="0" ixz="0" iyy="0.15895833333333334" iyz="0" izz="0.15125" />
    </inertial>
    <visual>
      <origin xyz="0.0 0.0 0.1" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.11" length="0.2" />
      </geometry>
      <material name="grey" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.1" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.11" length="0.2" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_1" type="revolute">
    <parent link="base_link" />
    <child link="link_1" />
    <origin xyz="0.0 0.0 0.2" rpy="0.0 0.0 0.0" />
    <axis xyz="0.0 0.0 1.0" />
    <limit lower="-2.967" upper="2.967" velocity="6.28" effort="220.0" />
    <dynamics damping="0.5" friction="0.0" />
  </joint>
  <link name="link_1">
    <inertial>
      <origin xyz="0.0 0.0 0.12" rpy="0.0 0.0 0.0" />
      <mass value="12.0" />
      <inertia ixx="0.089575" ixy="0" ixz="0" iyy="0.089575" iyz="0" izz="0.054150000000000004" />
    </inertial>
    <visual>
      <origin xyz="0.0 0.0 0.1" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.095" length="0.2" />
      </geometry>
      <material name="orange" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.1" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.095" length="0.2" />
      </geometry>
    </collision>
    <visual>
      <origin xyz="0.025 0.0 0.2" rpy="1.5707963267948966 0.0 0.0" />
      <geometry>
        <cylinder radius="0.085" length="0.2" />
      </geometry>
      <material name="orange" />
    </visual>
    <collision>
      <origin xyz="0.025 0.0 0.2" rpy="1.5707963267948966 0.0 0.0" />
      <geometry>
        <cylinder radius="0.085" length="0.2" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_2" type="revolute">
    <parent link="link_1" />
    <child link="link_2" />
    <origin xyz="0.025 0.0 0.2" rpy="0.0 0.0 0.0" />
    <axis xyz="0.0 1.0 0.0" />
    <limit lower="-2.0" upper="2.3" velocity="5.24" effort="260.0" />
    <dynamics damping="0.5" friction="0.0" />
  </joint>
  <link name="link_2">
    <inertial>
      <origin xyz="0.0 0.0 0.2275" rpy="0.0 0.0 0.0" />
      <mass value="8.0" />
      <inertia ixx="0.14228333333333334" ixy="0" ixz="0" iyy="0.14341666666666666" iyz="0" izz="0.009666666666666665" />
    </inertial>
    <visual>
      <origin xyz="0.0 0.0 0.2275" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.09 0.08 0.455" />
      </geometry>
      <material name="orange" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.2275" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.09 0.08 0.455" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_3" type="revolute">
    <parent link="link_2" />
    <child link="link_3" />
    <origin xyz="0.0 0.0 0.455" rpy="0.0 0.0 0.0" />
    <axis xyz="0.0 1.0 0.0" />
    <limit lower="-2.094" upper="2.72" velocity="6.28" effort="130.0" />
    <dynamics damping="0.5" friction="0.0" />
  </joint>
  <link name="link_3">
    <inertial>
      <origin xyz="0.03 0.0 0.035" rpy="0.0 0.0 0.0" />
      <mass value="5.0" />
      <inertia ixx="0.009208333333333334" ixy="0" ixz="0" iyy="0.017666666666666667" iyz="0" izz="0.018541666666666665" />
    </inertial>
    <visual>
      <origin xyz="0.0 0.0 0.0" rpy="1.5707963267948966 0.0 0.0" />
      <geometry>
        <cylinder radius="0.07" length="0.14" />
      </geometry>
      <material name="orange" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.0" rpy="1.5707963267948966 0.0 0.0" />
      <geometry>
        <cylinder radius="0.07" length="0.14" />
      </geometry>
    </collision>
    <visual>
      <origin xyz="0.03 0.0 0.035" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.18 0.11 0.1" />
      </geometry>
      <material name="orange" />
    </visual>
    <collision>
      <origin xyz="0.03 0.0 0.035" rpy="0.0 0.0 0.0" />
      <geometry>
        <box size="0.18 0.11 0.1" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_4" type="revolute">
    <parent link="link_3" />
    <child link="link_4" />
    <origin xyz="0.12 0.0 0.035" rpy="0.0 0.0 0.0" />
    <axis xyz="1.0 0.0 0.0" />
    <limit lower="-4.712" upper="4.712" velocity="6.65" effort="40.0" />
    <dynamics damping="0.5" friction="0.0" />
  </joint>
  <link name="link_4">
    <inertial>
      <origin xyz="0.15 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="3.0" />
      <inertia ixx="0.0030375000000000003" ixy="0" ixz="0" iyy="0.024018749999999995" iyz="0" izz="0.024018749999999995" />
    </inertial>
    <visual>
      <origin xyz="0.125 0.0 0.0" rpy="0.0 1.5707963267948966 0.0" />
      <geometry>
        <cylinder radius="0.045" length="0.25" />
      </geometry>
      <material name="orange" />
    </visual>
    <collision>
      <origin xyz="0.125 0.0 0.0" rpy="0.0 1.5707963267948966 0.0" />
      <geometry>
        <cylinder radius="0.045" length="0.25" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_5" type="revolute">
    <parent link="link_4" />
    <child link="link_5" />
    <origin xyz="0.3 0.0 0.0" rpy="0.0 0.0 0.0" />
    <axis xyz="0.0 1.0 0.0" />
    <limit lower="-2.094" upper="2.094" velocity="6.77" effort="40.0" />
    <dynamics damping="0.5" friction="0.0" />
  </joint>
  <link name="link_5">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="1.5" />
      <inertia ixx="0.0015031250000000001" ixy="0" ixz="0" iyy="0.0015031250000000001" iyz="0" izz="0.0012" />
    </inertial>
    <visual>
      <origin xyz="0.0 0.0 0.0" rpy="1.5707963267948966 0.0 0.0" />
      <geometry>
        <cylinder radius="0.04" length="0.085" />
      </geometry>
      <material name="orange" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.0" rpy="1.5707963267948966 0.0 0.0" />
      <geometry>
        <cylinder radius="0.04" length="0.085" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_6" type="revolute">
    <parent link="link_5" />
    <child link="link_6" />
    <origin xyz="0.065 0.0 0.0" rpy="0.0 0.0 0.0" />
    <axis xyz="1.0 0.0 0.0" />
    <limit lower="-6.109" upper="6.109" velocity="10.7" effort="25.0" />
    <dynamics damping="0.5" friction="0.0" />
  </joint>
  <link name="link_6">
    <inertial>
      <origin xyz="0.0075 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="0.3" />
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="8e-05" iyz="0" izz="8e-05" />
    </inertial>
    <visual>
      <origin xyz="0.0075 0.0 0.0" rpy="0.0 1.5707963267948966 0.0" />
      <geometry>
        <cylinder radius="0.032" length="0.015" />
      </geometry>
      <material name="dark" />
    </visual>
    <collision>
      <origin xyz="0.0075 0.0 0.0" rpy="0.0 1.5707963267948966 0.0" />
      <geometry>
        <cylinder radius="0.032" length="0.015" />
      </geometry>
    </collision>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="link_6" />
    <child link="flange" />
    <origin xyz="0.015 0.0 0.0" rpy="0.0 1.5707963267948966 0.0" />
  </joint>
  <link name="flange">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="0.05" />
      <inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="1e-05" />
    </inertial>
  </link>
  <joint name="head_mount_joint" type="fixed">
    <parent link="flange" />
    <child link="head_mount" />
    <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
  </joint>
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
