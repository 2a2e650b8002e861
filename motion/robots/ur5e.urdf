<?xml version="1.0"?>
<robot name="ur5e">
  <link name="base"/>
  <joint name="arm_mount" type="fixed">
    <parent link="base"/>
    <child link="base_link"/>
    <origin xyz="0.0 0.0 0.0" rpy="0.0 -0.0 0.0"/>
  </joint>
  <link name="base_link">
    <collision>
      <origin xyz="0.0 0.0 0.044687500000000005" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.075" length="0.08937500000000001"/></geometry>
    </collision>
  </link>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0.0 0.0 0.0" rpy="0.0 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="shoulder_link">
    <collision>
      <origin xyz="0.0 0.0 0.1259375" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.06" length="0.073125"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.0 -0.06665 0.1625" rpy="1.5707963267948966 0.0 0.0"/>
      <geometry><cylinder radius="0.06" length="0.1333"/></geometry>
    </collision>
  </link>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0.0 0.0 0.1625" rpy="1.5707963267948966 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="upper_arm_link">
    <collision>
      <origin xyz="-0.2125 0.0 0.1333" rpy="0.0 1.5707963267948966 0.0"/>
      <geometry><cylinder radius="0.045" length="0.425"/></geometry>
    </collision>
  </link>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="-0.425 0.0 0.0" rpy="0.0 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="forearm_link">
    <collision>
      <origin xyz="-0.1961 0.0 0.007" rpy="0.0 1.5707963267948966 0.0"/>
      <geometry><cylinder radius="0.038" length="0.3922"/></geometry>
    </collision>
  </link>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="-0.3922 0.0 0.0" rpy="0.0 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="wrist_1_link">
    <collision>
      <origin xyz="0.0 0.0 0.08915000000000001" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.038" length="0.0883"/></geometry>
    </collision>
  </link>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0.0 0.0 0.1333" rpy="1.5707963267948966 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="wrist_2_link">
    <collision>
      <origin xyz="0.0 0.0 0.04985" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.038" length="0.0997"/></geometry>
    </collision>
  </link>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0.0 0.0 0.0997" rpy="-1.5707963267948966 -0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" velocity="3.141592653589793" effort="330.0"/>
  </joint>
  <link name="wrist_3_link">
    <collision>
      <origin xyz="0.0 0.0 0.040299999999999996" rpy="0.0 0.0 0.0"/>
      <geometry><cylinder radius="0.038" length="0.08059999999999999"/></geometry>
    </collision>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="flange"/>
    <origin xyz="0.0 0.0 0.0996" rpy="0.0 -0.0 0.0"/>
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
