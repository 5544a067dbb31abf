<?xml version="1.0"?>
<!-- defwam: Franka Panda arm (kinematics, limits and collision meshes of franka_ros panda_description, as
     shipped by the example-robot-data package, Apache-2.0) with a paddle end-effector instead of the hand.
     Paddle (ours): a shaft (cylinder r=0.01 m, 0.08 m long) on the flange and a flat blade, a box
     0.12 (x) x 0.02 (y) x 0.06 (z) m, whose centre is 0.11 m below the flange. The paddle frame is turned
     -45 deg about z like franka_ros' hand, so the blade's long side is the hand's x axis and it pushes
     along +-y. panda_paddle_tcp is the centre of the blade's lower edge (0.14 m from the flange). -->
<robot name="panda_paddle">
  <link name="panda_link0">
    <collision><geometry><mesh filename="package://example-robot-data/robots/panda_description/meshes/collision/link0.stl"/></geometry></collision>
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_joint1" type="revolute">
    <origin rpy="0 0 0" xyz="0 0 0.333"/>
    <parent link="panda_link0"/><child link="panda_link1"/><axis xyz="0 0 1"/>
    <limit effort="87.0" lower="-2.8973" upper="2.8973" velocity="2.175"/>
  </joint>
  <link name="panda_link1">
    <collision><geometry><mesh filename="package://example-robot-data/robots/panda_description/meshes/collision/link1.stl"/></geometry></collision>
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_joint2" type="revolute">
    <origin rpy="-1.5707963267948966 0 0" xyz="0 0 0"/>
    <parent link="panda_link1"/><child link="panda_link2"/><axis xyz="0 0 1"/>
    <limit effort="87.0" lower="-1.7628" upper="1.7628" velocity="2.175"/>
  </joint>
  <link name="panda_link2">
    <collision><geometry><mesh filename="package://example-robot-data/robots/panda_description/meshes/collision/link2.stl"/></geometry></collision>
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_joint3" type="revolute">
    <origin rpy="1.5707963267948966 0 0" xyz="0 -0.316 0"/>
    <parent link="panda_link2"/><child link="panda_link3"/><axis xyz="0 0 1"/>
    <limit effort="87.0" lower="-2.8973" upper="2.8973" velocity="2.175"/>
  </joint>
  <link name="panda_link3">
    <collision><geometry><mesh filename="package://example-robot-data/robots/panda_description/meshes/collision/link3.stl"/></geometry></collision>
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_joint4" type="revolute">
    <origin rpy="1.5707963267948966 0 0" xyz="0.0825 0 0"/>
    <parent link="panda_link3"/><child link="panda_link4"/><axis xyz="0 0 1"/>
    <limit effort="87.0" lower="-3.0718" upper="-0.0698" velocity="2.175"/>
  </joint>
  <link name="panda_link4">
    <collision><geometry><mesh filename="package://example-robot-data/robots/panda_description/meshes/collision/link4.stl"/></geometry></collision>
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_joint5" type="revolute">
    <origin rpy="-1.5707963267948966 0 0" xyz="-0.0825 0.384 0"/>
    <parent link="panda_link4"/><child link="panda_link5"/><axis xyz="0 0 1"/>
    <limit effort="12.0" lower="-2.8973" upper="2.8973" velocity="2.61"/>
  </joint>
  <link name="panda_link5">
    <collision><geometry><mesh filename="package://example-robot-data/robots/panda_description/meshes/collision/link5.stl"/></geometry></collision>
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_joint6" type="revolute">
    <origin rpy="1.5707963267948966 0 0" xyz="0 0 0"/>
    <parent link="panda_link5"/><child link="panda_link6"/><axis xyz="0 0 1"/>
    <limit effort="12.0" lower="-0.0175" upper="3.7525" velocity="2.61"/>
  </joint>
  <link name="panda_link6">
    <collision><geometry><mesh filename="package://example-robot-data/robots/panda_description/meshes/collision/link6.stl"/></geometry></collision>
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_joint7" type="revolute">
    <origin rpy="1.5707963267948966 0 0" xyz="0.088 0 0"/>
    <parent link="panda_link6"/><child link="panda_link7"/><axis xyz="0 0 1"/>
    <limit effort="12.0" lower="-2.8973" upper="2.8973" velocity="2.61"/>
  </joint>
  <link name="panda_link7">
    <collision><geometry><mesh filename="package://example-robot-data/robots/panda_description/meshes/collision/link7.stl"/></geometry></collision>
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <link name="panda_link8">
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.0"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_joint8" type="fixed"><origin rpy="0 0 0" xyz="0 0 0.107"/><parent link="panda_link7"/><child link="panda_link8"/></joint>
  <link name="panda_paddle">
    <!-- shaft -->
    <collision><origin rpy="0 0 0" xyz="0 0 0.04"/><geometry><cylinder radius="0.01" length="0.08"/></geometry></collision>
    <!-- blade -->
    <collision><origin rpy="0 0 0" xyz="0 0 0.11"/><geometry><box size="0.12 0.02 0.06"/></geometry></collision>
    <visual><origin rpy="0 0 0" xyz="0 0 0.11"/><geometry><box size="0.12 0.02 0.06"/></geometry></visual>
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.3"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_paddle_joint" type="fixed"><origin rpy="0 0 -0.7853981633974483" xyz="0 0 0"/><parent link="panda_link8"/><child link="panda_paddle"/></joint>
  <link name="panda_paddle_tcp">
    <inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.0"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="panda_paddle_tcp_joint" type="fixed"><origin rpy="0 0 0" xyz="0 0 0.14"/><parent link="panda_paddle"/><child link="panda_paddle_tcp"/></joint>
</robot>
