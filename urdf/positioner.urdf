<?xml version="1.0"?>
<robot name="sewtwin_positioner">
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
  <link name="link_0">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="40.0" />
      <inertia ixx="1.0" ixy="0" ixz="0" iyy="1.0" iyz="0" izz="1.0" />
    </inertial>
    <visual>
      <origin xyz="0.0 0.0 -0.125" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.08" length="0.25" />
      </geometry>
      <material name="grey" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 -0.125" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.08" length="0.25" />
      </geometry>
    </collision>
  </link>
  <joint name="joint_1" type="revolute">
    <parent link="link_0" />
    <child link="link_1_rot" />
    <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
    <axis xyz="0 0 1" />
    <limit lower="-1e3" upper="1e3" velocity="5" effort="500" />
  </joint>
  <link name="link_1_rot">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="2.0" />
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01" />
    </inertial>
    <visual>
      <origin xyz="0.0 0.0 0.01" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.09" length="0.02" />
      </geometry>
      <material name="steel" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.01" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.09" length="0.02" />
      </geometry>
    </collision>
    <visual>
      <origin xyz="0.0 0.0 0.05" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.015" length="0.1" />
      </geometry>
      <material name="steel" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.05" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.015" length="0.1" />
      </geometry>
    </collision>
  </link>
  <joint name="frame_1" type="fixed">
    <parent link="link_1_rot" />
    <child link="link_1" />
    <origin xyz="0.0 0.0 0.1" rpy="-1.5707963267948963 0.0 0.0" />
  </joint>
  <link name="link_1">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="0.01" />
      <inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="1e-05" />
    </inertial>
  </link>
  <joint name="joint_2" type="revolute">
    <parent link="link_1" />
    <child link="link_2_rot" />
    <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
    <axis xyz="0 0 1" />
    <limit lower="-1e3" upper="1e3" velocity="5" effort="500" />
  </joint>
  <link name="link_2_rot">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="2.0" />
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01" />
    </inertial>
    <visual>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.012" length="0.06" />
      </geometry>
      <material name="steel" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <geometry>
        <cylinder radius="0.012" length="0.06" />
      </geometry>
    </collision>
  </link>
  <joint name="frame_2" type="fixed">
    <parent link="link_2_rot" />
    <child link="link_2" />
    <origin xyz="0.0 0.0 0.0" rpy="1.5707963267948963 0.0 0.0" />
  </joint>
  <link name="link_2">
    <inertial>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <mass value="0.01" />
      <inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="1e-05" />
    </inertial>
  </link>
  <joint name="pbase_joint" type="fixed">
    <parent link="link_2" />
    <child link="pbase" />
    <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
  </joint>
  <link name="pbase">
    <inertial>
      <origin xyz="0.0 0.0 0.06" rpy="0.0 0.0 0.0" />
      <mass value="1.5" />
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01" />
    </inertial>
    <visual>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <geometry>
        <mesh filename="./template_shell.obj" scale="1 1 1" />
      </geometry>
      <material name="fabric" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <geometry>
        <mesh filename="./template_shell.obj" scale="1 1 1" />
      </geometry>
    </collision>
    <visual>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <geometry>
        <mesh filename="./template_plate.obj" scale="1 1 1" />
      </geometry>
      <material name="wood" />
    </visual>
    <collision>
      <origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.0" />
      <geometry>
        <mesh filename="./template_plate.obj" scale="1 1 1" />
      </geometry>
    </collision>
  </link>
</robot>
