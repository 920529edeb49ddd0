<?xml version="1.0"?>
<!--
  ARX-R5-like 6-DoF arm with a parallel two-finger gripper (URDF).

  Same kinematic chain and inertials as arx_r5.xml (MJCF); parameters and
  their sources are tabled in robots/arx_r5/README.md. Geometry is primitive
  and approximate (visual + collision). The fixed frame `tcp` sits 0.155 m
  along link6 x. finger_right mimics finger_left (mirrored axes, both 0..0.044 m).
-->
<robot name="arx_r5">
  <material name="dark"><color rgba="0.22 0.22 0.24 1"/></material>
  <material name="light"><color rgba="0.75 0.75 0.78 1"/></material>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.423"/>
      <inertia ixx="3.77e-4" ixy="0" ixz="0" iyy="3.77e-4" iyz="0" izz="5.29e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.028" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.056"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.028" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.056"/></geometry>
    </collision>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.0565" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="2.618" velocity="5.0" effort="30"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.01 0 0.025" rpy="0 0 0"/>
      <mass value="0.097"/>
      <inertia ixx="5.0e-5" ixy="0" ixz="0" iyy="5.0e-5" iyz="0" izz="5.9e-5"/>
    </inertial>
    <visual>
      <origin xyz="0.01 0 0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.038" length="0.04"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0.01 0 0.02" rpy="0 0 0"/>
      <geometry><cylinder radius="0.038" length="0.04"/></geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.02 0 0.047" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.05" upper="3.5" velocity="5.0" effort="40"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="-0.132 0 0" rpy="0 0 0"/>
      <mass value="1.148"/>
      <inertia ixx="5.17e-4" ixy="0" ixz="0" iyy="6.93e-3" iyz="0" izz="6.93e-3"/>
    </inertial>
    <visual>
      <origin xyz="-0.132 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.028" length="0.204"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="-0.132 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.028" length="0.204"/></geometry>
    </collision>
  </link>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="-0.264 0 0" rpy="3.141592653589793 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.1" upper="3.2" velocity="5.5" effort="30"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0.12 0 -0.03" rpy="0 0 0"/>
      <mass value="0.741"/>
      <inertia ixx="2.32e-4" ixy="0" ixz="0" iyy="3.98e-3" iyz="0" izz="3.98e-3"/>
    </inertial>
    <visual>
      <origin xyz="0.1225 0 -0.0325" rpy="0 1.8094056 0"/>
      <geometry><cylinder radius="0.024" length="0.1904"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0.1225 0 -0.0325" rpy="0 1.8094056 0"/>
      <geometry><cylinder radius="0.024" length="0.1904"/></geometry>
    </collision>
  </link>

  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0.245 0 -0.06" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.6" upper="1.55" velocity="5.5" effort="15"/>
  </joint>

  <link name="link4">
    <inertial>
      <origin xyz="0.034 0 -0.043" rpy="0 0 0"/>
      <mass value="0.117"/>
      <inertia ixx="1.0e-4" ixy="0" ixz="0" iyy="1.0e-4" iyz="0" izz="6.0e-5"/>
    </inertial>
    <visual>
      <origin xyz="0.033875 0 -0.03" rpy="0 2.2956034 0"/>
      <geometry><cylinder radius="0.026" length="0.0905"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0.033875 0 -0.03" rpy="0 2.2956034 0"/>
      <geometry><cylinder radius="0.026" length="0.0905"/></geometry>
    </collision>
  </link>

  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0.06775 -5e-05 -0.0865" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.57" upper="1.57" velocity="5.0" effort="10"/>
  </joint>

  <link name="link5">
    <inertial>
      <origin xyz="0.015 0 0.045" rpy="0 0 0"/>
      <mass value="0.635"/>
      <inertia ixx="5.7e-4" ixy="0" ixz="0" iyy="5.7e-4" iyz="0" izz="2.86e-4"/>
    </inertial>
    <visual>
      <origin xyz="0.005 0 0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.07"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0.005 0 0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.07"/></geometry>
    </collision>
  </link>

  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0.02895 0 0.0865" rpy="3.141592653589793 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.0" upper="2.0" velocity="5.0" effort="10"/>
  </joint>

  <link name="link6">
    <inertial>
      <origin xyz="0.05 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="3.7e-4" ixy="0" ixz="0" iyy="5.2e-4" iyz="0" izz="6.8e-4"/>
    </inertial>
    <visual>
      <origin xyz="0.045 0 0" rpy="0 0 0"/>
      <geometry><box size="0.09 0.1 0.05"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0.045 0 0" rpy="0 0 0"/>
      <geometry><box size="0.09 0.1 0.05"/></geometry>
    </collision>
  </link>

  <joint name="tcp_joint" type="fixed">
    <parent link="link6"/>
    <child link="tcp"/>
    <origin xyz="0.155 0 0" rpy="0 0 0"/>
  </joint>

  <link name="tcp"/>

  <joint name="finger_left" type="prismatic">
    <parent link="link6"/>
    <child link="finger_left_link"/>
    <origin xyz="0.09 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.044" velocity="0.15" effort="10"/>
  </joint>

  <link name="finger_left_link">
    <inertial>
      <origin xyz="0.045 0.005 0" rpy="0 0 0"/>
      <mass value="0.04"/>
      <inertia ixx="1.81e-6" ixy="0" ixz="0" iyy="1.33e-5" iyz="0" izz="1.25e-5"/>
    </inertial>
    <visual>
      <origin xyz="0.045 0.005 0" rpy="0 0 0"/>
      <geometry><box size="0.09 0.01 0.024"/></geometry>
      <material name="light"/>
    </visual>
    <collision>
      <origin xyz="0.045 0.005 0" rpy="0 0 0"/>
      <geometry><box size="0.09 0.01 0.024"/></geometry>
    </collision>
  </link>

  <joint name="finger_right" type="prismatic">
    <parent link="link6"/>
    <child link="finger_right_link"/>
    <origin xyz="0.09 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.044" velocity="0.15" effort="10"/>
    <mimic joint="finger_left" multiplier="1" offset="0"/>
  </joint>

  <link name="finger_right_link">
    <inertial>
      <origin xyz="0.045 -0.005 0" rpy="0 0 0"/>
      <mass value="0.04"/>
      <inertia ixx="1.81e-6" ixy="0" ixz="0" iyy="1.33e-5" iyz="0" izz="1.25e-5"/>
    </inertial>
    <visual>
      <origin xyz="0.045 -0.005 0" rpy="0 0 0"/>
      <geometry><box size="0.09 0.01 0.024"/></geometry>
      <material name="light"/>
    </visual>
    <collision>
      <origin xyz="0.045 -0.005 0" rpy="0 0 0"/>
      <geometry><box size="0.09 0.01 0.024"/></geometry>
    </collision>
  </link>
</robot>
