<?xml version="1.0"?>
<robot name="ur10e">
  <link name="base"/>
  <joint name="arm_mount" type="fixed">
    <parent link="base"/>
    <child link="base_link"/>
    <origin xyz="0.0 0.0 0.0" rpy="0.0 -0.0 0.0"/>
  </joint>
  <link name="base_link">
    <collision>
      <origin xyz="0.0 0.0 0.0496925" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.095" length="0.099385"/></geometry>
    </collision>
  </link>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0.0 0.0 0.0" rpy="0.0 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="2.0943951023931953" effort="330.0"/>
  </joint>
  <link name="shoulder_link">
    <collision>
      <origin xyz="0.0 0.0 0.14004250000000001" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.075" length="0.081315"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.0 -0.087075 0.1807" rpy="1.5707963267948966 0.0 0.0"/>
      <geometry><cylinder radius="0.075" length="0.17415"/></geometry>
    </collision>
  </link>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0.0 0.0 0.1807" rpy="1.5707963267948966 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="2.0943951023931953" effort="330.0"/>
  </joint>
  <link name="upper_arm_link">
    <collision>
      <origin xyz="-0.30635 0.0 0.17415" rpy="0.0 1.5707963267948966 0.0"/>
      <geometry><cylinder radius="0.054" length="0.6127"/></geometry>
    </collision>
  </link>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="-0.6127 0.0 0.0" rpy="0.0 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="forearm_link">
    <collision>
      <origin xyz="-0.285775 0.0 0.04" rpy="0.0 1.5707963267948966 0.0"/>
      <geometry><cylinder radius="0.045" length="0.57155"/></geometry>
    </collision>
  </link>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="-0.57155 0.0 0.0" rpy="0.0 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="wrist_1_link">
    <collision>
      <origin xyz="0.0 0.0 0.129575" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.045" length="0.08915000000000001"/></geometry>
    </collision>
  </link>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0.0 0.0 0.17415" rpy="1.5707963267948966 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="wrist_2_link">
    <collision>
      <origin xyz="0.0 0.0 0.059925" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.045" length="0.11985"/></geometry>
    </collision>
  </link>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0.0 0.0 0.11985" rpy="-1.5707963267948966 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="wrist_3_link">
    <collision>
      <origin xyz="0.0 0.0 0.047025" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.045" length="0.09405"/></geometry>
    </collision>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="flange"/>
    <origin xyz="0.0 0.0 0.11655" rpy="0.0 -0.0 0.0"/>
  </joint>
  <link name="flange">
    <collision>
      <origin xyz="0.0 0.0 0.06499999999999999" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.04" length="0.12999999999999998"/></geometry>
    </collision>
  </link>
  <joint name="tcp_joint" type="fixed">
    <parent link="flange"/>
    <child link="tcp"/>
    <origin xyz="0.0 0.0 0.25" rpy="0.0 -0.0 0.0"/>
  </joint>
  <link name="tcp"/>
  <joint name="camera_joint" type="fixed">
    <parent link="flange"/>
    <child link="camera"/>
    <origin xyz="0.0 0.0 0.0" rpy="0.0 -0.0 0.0"/>
  </joint>
  <link name="camera"/>
</robot>
