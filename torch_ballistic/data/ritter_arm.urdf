<?xml version="1.0"?>
<!--
  The three-link arm of Ritter, Martinetz & Schulten, ch. 11.1 / 13.
  Base frame: origin at the arm's base, xy-plane = table surface, z up.
  yaw about +z at the origin; a 0.5 m column; shoulder and elbow about -y
  (positive angles raise the arm); upper arm and forearm 0.75 m each.
  Three unit point masses (zero rotational inertia): at the shoulder
  ("middle joint"), at the elbow ("front joint") and at the tip.
  Every number here is exact in float32.
-->
<robot name="ritter_arm">
  <link name="base"/>
  <link name="column"/>
  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
  <link name="forearm">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
  <link name="tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>

  <joint name="yaw" type="continuous">
    <parent link="base"/>
    <child link="column"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>
  <joint name="shoulder" type="continuous">
    <parent link="column"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.5" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>
  <joint name="elbow" type="continuous">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0.75 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
  </joint>
  <joint name="tip_joint" type="fixed">
    <parent link="forearm"/>
    <child link="tip"/>
    <origin xyz="0.75 0 0" rpy="0 0 0"/>
  </joint>
</robot>
