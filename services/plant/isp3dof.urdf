<?xml version="1.0"?>
<!-- 3-DOF inertially stabilized platform of Reis, Costa and Leite, Table 1.
     Inertias are about each body's centre of mass (see shared paper notes).
     Joint axes z, y, x (pan, tilt, roll); camera frame on body 3. -->
<robot name="isp3dof">
  <link name="base_link"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.2832" upper="6.2832" effort="12.2" velocity="10"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.006 0.023 0.326" rpy="0 0 0"/>
      <mass value="18.9"/>
      <inertia ixx="2.42" ixy="0" ixz="0" iyy="0.58" iyz="0" izz="1.93"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.436" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.5708" upper="1.5708" effort="12.2" velocity="10"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="-0.094 0.006 0.059" rpy="0 0 0"/>
      <mass value="21.0"/>
      <inertia ixx="1.12" ixy="0" ixz="0" iyy="0.92" iyz="0" izz="0.88"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="-0.254 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="12.2" velocity="10"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.336 0.006 -0.023" rpy="0 0 0"/>
      <mass value="26.5"/>
      <inertia ixx="0.54" ixy="0" ixz="0" iyy="0.93" iyz="0" izz="0.86"/>
    </inertial>
  </link>
  <joint name="camera_joint" type="fixed">
    <parent link="link3"/>
    <child link="camera"/>
    <origin xyz="0.555 0 0.014" rpy="0 0 0"/>
  </joint>
  <link name="camera"/>
</robot>
