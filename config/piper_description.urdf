<?xml version="1.0"?>
<!--
  AgileX Piper 6-DOF arm: kinematic chain only (no meshes, no inertias).
  Joint origins follow the published piper_ros `piper_description.urdf` figures for firmware
  S-V1.6-3 and later (the "2 degree" variant: joint2 pitch -0.10095 - 0.0349066 rad, joint3 yaw -1.7939 rad).
  Joint signs and zeros equal the CAN joint values, so CAN angles (rad) go straight into q[0:6].
  link6 is the flange (the frame of the 0x2A2-0x2A4 end-pose feedback).
  Limits are the URDF ones (rad / m); effort and velocity are placeholders that only urdfdom requires.
-->
<robot name="piper">
  <link name="base_link"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="link3"/>
  <link name="link4"/>
  <link name="link5"/>
  <link name="link6"/>
  <link name="gripper_base"/>
  <link name="link7"/>
  <link name="link8"/>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.123" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.618" effort="100" velocity="3"/>
  </joint>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0" rpy="1.5708 -0.1359 -3.1416"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="3.14" effort="100" velocity="3"/>
  </joint>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.28503 0 0" rpy="0 0 -1.7939"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967" upper="0" effort="100" velocity="3"/>
  </joint>

  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="-0.021984 -0.25075 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.745" upper="1.745" effort="100" velocity="3"/>
  </joint>

  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.22" upper="1.22" effort="100" velocity="3"/>
  </joint>

  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="8.8259e-05 -0.091 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" effort="100" velocity="3"/>
  </joint>

  <joint name="joint6_to_gripper_base" type="fixed">
    <parent link="link6"/>
    <child link="gripper_base"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <!-- Fingers slide along -/+y of link6; opening width = q7 - q8. -->
  <joint name="joint7" type="prismatic">
    <parent link="gripper_base"/>
    <child link="link7"/>
    <origin xyz="0 0 0.1358" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="0.035" effort="10" velocity="0.5"/>
  </joint>

  <joint name="joint8" type="prismatic">
    <parent link="gripper_base"/>
    <child link="link8"/>
    <origin xyz="0 0 0.1358" rpy="1.5708 0 -3.1416"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-0.035" upper="0" effort="10" velocity="0.5"/>
  </joint>
</robot>
