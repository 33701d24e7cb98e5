<?xml version="1.0" encoding="utf-8"?>
<!-- A made-up 6-DoF arm written for tests/test_dynamics.py, the way URDFs are found in the wild: revolute,
     prismatic, continuous and fixed joints, oblique (non-unit) axes, rotated inertia frames with full tensors,
     a massless link, links fixed off the chain, a two-finger gripper whose fingers leave the chain (one a
     mimic), and elements that carry no kinematics or inertia and whose values do not parse: a <transmission>
     with <mechanicalReduction>reduction</mechanicalReduction> (as in a vendor xArm6 description), <gazebo>
     blocks, a <ros2_control> block and an unknown tag. -->
<robot name="junk_arm" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <material name="grey"><color rgba="0.5 0.5 0.5 1"/></material>
  <link name="world"/>
  <joint name="world_mount" type="fixed">
    <parent link="world"/><child link="base"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.2 -0.1 0.7"/>
  </joint>
  <link name="base">
    <inertial><origin xyz="0 0 0.05"/><mass value="3.0"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.03"/></inertial>
    <visual><geometry><cylinder radius="0.08" length="0.1"/></geometry><material name="grey"/></visual>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.12" rpy="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-3.1" upper="3.1" effort="60" velocity="3.0"/>
    <dynamics damping="0.5" friction="0.2"/>
  </joint>
  <link name="l1">
    <inertial><origin xyz="0.01 0.02 0.08" rpy="0.3 0.1 -0.2"/><mass value="2.3"/>
      <inertia ixx="0.015" ixy="0.001" ixz="-0.0008" iyy="0.012" iyz="0.0005" izz="0.009"/></inertial>
    <collision><geometry><box size="0.1 0.1 0.15"/></geometry></collision>
  </link>
  <joint name="j2" type="revolute">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0.03 0 0.15" rpy="1.5707963267948966 0 0"/><axis xyz="0 2 0"/>
    <limit lower="-2.0" upper="2.0" effort="60" velocity="3.0"/>
    <dynamics damping="0.4"/>
    <safety_controller soft_lower_limit="-1.9" soft_upper_limit="1.9" k_position="15" k_velocity="10"/>
  </joint>
  <link name="l2">
    <inertial><origin xyz="0.15 0.01 -0.02" rpy="-0.4 0.2 0.5"/><mass value="3.1"/>
      <inertia ixx="0.008" ixy="-0.002" ixz="0.001" iyy="0.05" iyz="0.0007" izz="0.049"/></inertial>
  </link>
  <joint name="j3" type="prismatic">
    <parent link="l2"/><child link="l3"/>
    <origin xyz="0.3 0 0" rpy="0 0.2 0"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-0.1" upper="0.2" effort="200" velocity="0.5"/>
    <dynamics damping="20" friction="3"/>
  </joint>
  <link name="l3">
    <inertial><origin xyz="0.02 -0.01 0.05" rpy="0.1 0.6 -0.3"/><mass value="1.4"/>
      <inertia ixx="0.004" ixy="0.0003" ixz="0.0002" iyy="0.006" iyz="-0.0004" izz="0.003"/></inertial>
  </link>
  <joint name="camera_joint" type="fixed">
    <parent link="l3"/><child link="camera"/>
    <origin xyz="0.05 0.05 0.02" rpy="0 -0.5 1.2"/>
  </joint>
  <link name="camera">
    <inertial><origin xyz="0.01 0 0" rpy="0 0 0.4"/><mass value="0.3"/>
      <inertia ixx="0.0004" ixy="0.00005" ixz="0" iyy="0.0003" iyz="0" izz="0.0002"/></inertial>
  </link>
  <joint name="mid_fixed" type="fixed">
    <parent link="l3"/><child link="spacer"/>
    <origin xyz="0 0 0.1" rpy="0.5 0 -0.3"/>
  </joint>
  <link name="spacer"/>
  <joint name="j4" type="continuous">
    <parent link="spacer"/><child link="l4"/>
    <origin xyz="0.02 0.01 0.05" rpy="0 0 0"/><axis xyz="-1 0 0"/>
    <limit effort="20" velocity="4.0"/>
  </joint>
  <link name="l4">
    <inertial><origin xyz="0.05 0 0.01" rpy="0.7 -0.2 0.1"/><mass value="1.1"/>
      <inertia ixx="0.002" ixy="0.0001" ixz="-0.0002" iyy="0.003" iyz="0.0001" izz="0.0025"/></inertial>
  </link>
  <joint name="j5" type="revolute">
    <parent link="l4"/><child link="l5"/>
    <origin xyz="0.1 0 0" rpy="-0.3 0.4 0.2"/><axis xyz="0.3 -0.4 0.8"/>
    <limit lower="-2.5" upper="2.5" effort="20" velocity="4.0"/>
  </joint>
  <link name="l5">
    <inertial><origin xyz="0 0.03 0.02" rpy="0 0 0"/><mass value="0.8"/>
      <inertia ixx="0.001" ixy="0" ixz="0.0001" iyy="0.0012" iyz="0" izz="0.0009"/></inertial>
  </link>
  <joint name="j6" type="revolute">
    <parent link="l5"/><child link="l6"/>
    <origin xyz="0 0.06 0.04" rpy="0 0 0"/><axis xyz="0 0 -1"/>
    <limit lower="-6.2" upper="6.2" effort="10" velocity="5.0"/>
  </joint>
  <link name="l6">
    <inertial><origin xyz="0 0 0.01"/><mass value="0.3"/>
      <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0003"/></inertial>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="l6"/><child link="flange"/><origin xyz="0 0 0.03"/>
  </joint>
  <link name="flange"/>
  <joint name="tool_joint" type="fixed">
    <parent link="flange"/><child link="tool"/><origin xyz="0.01 0 0.04" rpy="0 0 0.785"/>
  </joint>
  <link name="tool">
    <inertial><origin xyz="0 0.01 0.03" rpy="0.2 0 0"/><mass value="0.6"/>
      <inertia ixx="0.0009" ixy="0.0001" ixz="0" iyy="0.001" iyz="0.0001" izz="0.0004"/></inertial>
  </link>
  <joint name="finger_left_joint" type="prismatic">
    <parent link="tool"/><child link="finger_left"/>
    <origin xyz="0 0.02 0.06"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/>
  </joint>
  <link name="finger_left">
    <inertial><origin xyz="0 0.005 0.02"/><mass value="0.05"/>
      <inertia ixx="0.00002" ixy="0" ixz="0" iyy="0.00002" iyz="0" izz="0.00001"/></inertial>
  </link>
  <joint name="finger_right_joint" type="prismatic">
    <parent link="tool"/><child link="finger_right"/>
    <origin xyz="0 -0.02 0.06"/><axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/>
    <mimic joint="finger_left_joint" multiplier="1" offset="0"/>
  </joint>
  <link name="finger_right">
    <inertial><origin xyz="0 -0.005 0.02"/><mass value="0.05"/>
      <inertia ixx="0.00002" ixy="0" ixz="0" iyy="0.00002" iyz="0" izz="0.00001"/></inertial>
  </link>

  <!-- no kinematics or inertia below: must be skipped, whatever they hold -->
  <transmission name="tran1">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="j1"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor1">
      <hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface>
      <mechanicalReduction>reduction</mechanicalReduction>
    </actuator>
  </transmission>
  <gazebo reference="l1"><material>Gazebo/Grey</material><mu1>high</mu1><selfCollide>maybe</selfCollide></gazebo>
  <gazebo><plugin name="gazebo_ros_control" filename="libgazebo_ros_control.so"><robotNamespace>/</robotNamespace></plugin></gazebo>
  <ros2_control name="arm" type="system">
    <hardware><plugin>mock_components/GenericSystem</plugin></hardware>
    <joint name="j1"><command_interface name="effort"><param name="min">-sixty</param></command_interface></joint>
  </ros2_control>
  <vendor_calibration serial="X-123"><offset joint="j2" value="n/a"/></vendor_calibration>
</robot>
