<?xml version="1.0"?>
<!--
Robotiq 2F-85-like parallel gripper on a 12.5 mm adapter plate, for Drake.

Numbers: /work/shared/facts/hardware.md section 4 (Robotiq 2F-85/2F-140
instruction manual via secondary copies [S]; MuJoCo Menagerie 2f85.xml [P]).

Simplification: the real gripper is a four-bar linkage per side that keeps
the pads parallel; here each finger is a PRISMATIC joint along the gripper's
y axis, which keeps the parallel-jaw behaviour (pads parallel, gap 85 mm to
0) without the linkage. The fingertip does not move along z as it closes.

Frames (all with z pointing out of the FR3 flange, away from the arm):
  robotiq_mount  origin at the face that bolts to the FR3 flange
                 (fr3_link8). The station welds it with rpy 0 0 -pi/4, as
                 Franka does for its hand.
  robotiq_base   the Robotiq mounting face, 0.0125 above robotiq_mount.
  left_finger / right_finger  origin at the centre of the pad's inner
                 (gripping) face; the fingers sit at +y / -y.
  robotiq_tcp    the pad centre (tool centre point), 0.154 above
                 robotiq_mount.

ASSUMPTION (UNVERIFIED in the facts sheet): the FR3-to-Robotiq adapter plate
is 12.5 mm thick. Everything above the adapter follows from it.

TCP derivation: the pad centre of the open gripper is 0.1415 m beyond the
Robotiq mounting face (hardware.md section 4 [D], from MM's geometry; the
ROS-I URDF agrees within 0.4 mm), so robotiq_tcp is 0.0125 + 0.1415 =
0.154 m from robotiq_mount along +z. (The real linkage moves the pads ~mm in z
while closing; the prismatic model keeps them at this height.)

Joints: q = 0 is open, the pad inner faces 0.085 m apart (stroke 85 mm);
q = 0.0425 is closed, the faces meet. Positive q closes both fingers: the left
finger (at +y) moves toward -y, the right finger mirrors it. The right finger
follows the left through a URDF mimic tag, which Drake turns into a coupler
constraint (needs a discrete plant with the SAP contact approximation). Only
left_finger_joint is actuated (left_finger_motor); its effort limit is the
datasheet's maximum grip force, 235 N; the station sets the working force and
the PD gains.

Mass: 0.925 kg total (datasheet): adapter 0.075 + base 0.77 + 2 x 0.04
fingers. The datasheet mass is the gripper's alone; the adapter's share is
taken out of the base so that the total stays at the datasheet value.

Size: height to the fingertips 0.1628 (datasheet) from the Robotiq mounting
face; width across the open fingers 0.1486 (datasheet).
-->
<robot name="robotiq_2f85" xmlns:drake="http://drake.mit.edu">

  <material name="robotiq_black"><color rgba="0.08 0.08 0.09 1"/></material>
  <material name="robotiq_dark_grey"><color rgba="0.22 0.22 0.24 1"/></material>
  <material name="robotiq_metal"><color rgba="0.72 0.73 0.75 1"/></material>
  <material name="robotiq_pad"><color rgba="0.03 0.03 0.03 1"/></material>

  <!-- Adapter plate, 75 mm diameter x 12.5 mm. No collision geometry: it lies
       inside the envelope of fr3_link7's capsule (radius 0.04, reaching
       0.013 beyond the flange), which already guards it. -->
  <link name="robotiq_mount">
    <inertial>
      <!-- Solid cylinder r 0.0375, h 0.0125, m 0.075. -->
      <origin xyz="0 0 0.00625" rpy="0 0 0"/>
      <mass value="0.075"/>
      <inertia ixx="2.734e-5" ixy="0" ixz="0" iyy="2.734e-5" iyz="0" izz="5.273e-5"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.00625" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0375" length="0.0125"/></geometry>
      <material name="robotiq_dark_grey"/>
    </visual>
  </link>

  <joint name="robotiq_base_joint" type="fixed">
    <origin xyz="0 0 0.0125" rpy="0 0 0"/>
    <parent link="robotiq_mount"/>
    <child link="robotiq_base"/>
  </joint>

  <!-- Body: the coupling (z 0 .. 0.012) and the gearbox housing (z 0.012 ..
       0.085, 0.06 deep in x, 0.09 wide in y). The collision starts 2.5 mm
       above the mounting face (0.015 above the flange) so that it clears
       fr3_link7's capsule at every arm configuration; the station still
       filters fr3_link7/fr3_link8 against the gripper. -->
  <link name="robotiq_base">
    <inertial>
      <!-- Box 0.06 x 0.09 x 0.085 with m 0.77, COM 0.045 above the face. -->
      <origin xyz="0 0 0.045" rpy="0 0 0"/>
      <mass value="0.77"/>
      <inertia ixx="9.83e-4" ixy="0" ixz="0" iyy="6.95e-4" iyz="0" izz="7.51e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.006" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0375" length="0.012"/></geometry>
      <material name="robotiq_dark_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.0485" rpy="0 0 0"/>
      <geometry><box size="0.06 0.09 0.073"/></geometry>
      <material name="robotiq_black"/>
    </visual>
    <visual>
      <!-- The lighter band across the housing's bottom, where the finger
           linkages are pinned. -->
      <origin xyz="0 0 0.079" rpy="0 0 0"/>
      <geometry><box size="0.062 0.092 0.012"/></geometry>
      <material name="robotiq_dark_grey"/>
    </visual>
    <collision name="coupling">
      <origin xyz="0 0 0.00725" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0375" length="0.0095"/></geometry>
    </collision>
    <collision name="housing">
      <origin xyz="0 0 0.0485" rpy="0 0 0"/>
      <geometry><box size="0.06 0.09 0.073"/></geometry>
    </collision>
  </link>

  <!-- Fingers. Frame origin at the pad's inner face centre, 0.1415 above the
       mounting face and 0.0425 off the centre line when open. Parts, in the
       left finger's frame (the right finger mirrors y):
         pad      22 x 8 x 18.75 mm (MM half-size 0.011 x 0.004 x 0.009375),
                  y 0 .. 0.008: its inner face is the gripping face.
         tip      metal plate behind the pad, y 0.008 .. 0.018, up to the
                  fingertip at z 0.0213 (0.1628 above the mounting face).
         linkage  stand-in for the outer links, y 0.012 .. 0.0318 (the
                  datasheet's 0.1486 m open width: 2 x (0.0425 + 0.0318)),
                  z from the housing (-0.0565) to the tip plate (-0.015).
       Pads: MM friction 0.7 static / 0.6 dynamic. Point-contact stiffness
       1e5 N/m: a 20 N grasp of a block sinks each pad ~0.2 mm into it
       (test_models.py, test_pads_hold_a_block). Each pad's collision is
       four 3 mm spheres at its corners (16 x 13 mm apart), their surfaces on
       the gripping face: point contact gives a box pad on a box face one
       contact point, which resists no torque about the closing axis, so a
       block held a few millimetres off its centre of mass swung down about
       the pads like a pendulum; four points give the patch's torsional
       friction. -->
  <link name="left_finger">
    <inertial>
      <origin xyz="0 0.016 -0.012" rpy="0 0 0"/>
      <mass value="0.04"/>
      <inertia ixx="2.33e-5" ixy="0" ixz="0" iyy="2.19e-5" iyz="0" izz="4.6e-6"/>
    </inertial>
    <visual>
      <origin xyz="0 0.004 0" rpy="0 0 0"/>
      <geometry><box size="0.022 0.008 0.01875"/></geometry>
      <material name="robotiq_pad"/>
    </visual>
    <visual>
      <origin xyz="0 0.013 0.00315" rpy="0 0 0"/>
      <geometry><box size="0.022 0.010 0.0363"/></geometry>
      <material name="robotiq_metal"/>
    </visual>
    <visual>
      <origin xyz="0 0.0219 -0.03575" rpy="0 0 0"/>
      <geometry><box size="0.022 0.0198 0.0415"/></geometry>
      <material name="robotiq_metal"/>
    </visual>
    <collision name="left_pad_0">
      <origin xyz="-0.008 0.003 -0.0065" rpy="0 0 0"/>
      <geometry><sphere radius="0.003"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.7"/>
        <drake:mu_dynamic value="0.6"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="left_pad_1">
      <origin xyz="-0.008 0.003 0.0065" rpy="0 0 0"/>
      <geometry><sphere radius="0.003"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.7"/>
        <drake:mu_dynamic value="0.6"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="left_pad_2">
      <origin xyz="0.008 0.003 -0.0065" rpy="0 0 0"/>
      <geometry><sphere radius="0.003"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.7"/>
        <drake:mu_dynamic value="0.6"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="left_pad_3">
      <origin xyz="0.008 0.003 0.0065" rpy="0 0 0"/>
      <geometry><sphere radius="0.003"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.7"/>
        <drake:mu_dynamic value="0.6"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="left_tip">
      <origin xyz="0 0.013 0.00315" rpy="0 0 0"/>
      <geometry><box size="0.022 0.010 0.0363"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.4"/>
        <drake:mu_dynamic value="0.3"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="left_linkage">
      <origin xyz="0 0.0219 -0.03575" rpy="0 0 0"/>
      <geometry><box size="0.022 0.0198 0.0415"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.4"/>
        <drake:mu_dynamic value="0.3"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
  </link>

  <link name="right_finger">
    <inertial>
      <origin xyz="0 -0.016 -0.012" rpy="0 0 0"/>
      <mass value="0.04"/>
      <inertia ixx="2.33e-5" ixy="0" ixz="0" iyy="2.19e-5" iyz="0" izz="4.6e-6"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.004 0" rpy="0 0 0"/>
      <geometry><box size="0.022 0.008 0.01875"/></geometry>
      <material name="robotiq_pad"/>
    </visual>
    <visual>
      <origin xyz="0 -0.013 0.00315" rpy="0 0 0"/>
      <geometry><box size="0.022 0.010 0.0363"/></geometry>
      <material name="robotiq_metal"/>
    </visual>
    <visual>
      <origin xyz="0 -0.0219 -0.03575" rpy="0 0 0"/>
      <geometry><box size="0.022 0.0198 0.0415"/></geometry>
      <material name="robotiq_metal"/>
    </visual>
    <collision name="right_pad_0">
      <origin xyz="-0.008 -0.003 -0.0065" rpy="0 0 0"/>
      <geometry><sphere radius="0.003"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.7"/>
        <drake:mu_dynamic value="0.6"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="right_pad_1">
      <origin xyz="-0.008 -0.003 0.0065" rpy="0 0 0"/>
      <geometry><sphere radius="0.003"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.7"/>
        <drake:mu_dynamic value="0.6"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="right_pad_2">
      <origin xyz="0.008 -0.003 -0.0065" rpy="0 0 0"/>
      <geometry><sphere radius="0.003"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.7"/>
        <drake:mu_dynamic value="0.6"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="right_pad_3">
      <origin xyz="0.008 -0.003 0.0065" rpy="0 0 0"/>
      <geometry><sphere radius="0.003"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.7"/>
        <drake:mu_dynamic value="0.6"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="right_tip">
      <origin xyz="0 -0.013 0.00315" rpy="0 0 0"/>
      <geometry><box size="0.022 0.010 0.0363"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.4"/>
        <drake:mu_dynamic value="0.3"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
    <collision name="right_linkage">
      <origin xyz="0 -0.0219 -0.03575" rpy="0 0 0"/>
      <geometry><box size="0.022 0.0198 0.0415"/></geometry>
      <drake:proximity_properties>
        <drake:mu_static value="0.4"/>
        <drake:mu_dynamic value="0.3"/>
        <drake:point_contact_stiffness value="1e5"/>
        <drake:hunt_crossley_dissipation value="10"/>
        <drake:relaxation_time value="0.01"/>
      </drake:proximity_properties>
    </collision>
  </link>

  <!-- Velocity limit 0.15 m/s per finger: the datasheet's maximum closing
       speed (150 mm/s), read as an upper bound on each finger. -->
  <joint name="left_finger_joint" type="prismatic">
    <origin xyz="0 0.0425 0.1415" rpy="0 0 0"/>
    <parent link="robotiq_base"/>
    <child link="left_finger"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.0425" velocity="0.15" effort="235"/>
  </joint>

  <joint name="right_finger_joint" type="prismatic">
    <origin xyz="0 -0.0425 0.1415" rpy="0 0 0"/>
    <parent link="robotiq_base"/>
    <child link="right_finger"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.0425" velocity="0.15" effort="235"/>
    <mimic joint="left_finger_joint" multiplier="1" offset="0"/>
  </joint>

  <transmission name="left_finger_transmission">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="left_finger_joint"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="left_finger_motor"/>
  </transmission>

  <!-- Tool centre point: the pad centre, 0.1415 above the mounting face,
       0.154 above robotiq_mount (see the derivation at the top). Massless:
       it only carries a frame. -->
  <link name="robotiq_tcp"/>
  <joint name="robotiq_tcp_joint" type="fixed">
    <origin xyz="0 0 0.1415" rpy="0 0 0"/>
    <parent link="robotiq_base"/>
    <child link="robotiq_tcp"/>
  </joint>

  <!-- The gripper's own parts never collide with each other: the fingers
       slide under the housing, and when the gripper closes on nothing the
       pads meet exactly at the joint limit, which would otherwise be
       reported as contact by collision checkers. -->
  <drake:collision_filter_group name="robotiq_gripper">
    <drake:member link="robotiq_mount"/>
    <drake:member link="robotiq_base"/>
    <drake:member link="left_finger"/>
    <drake:member link="right_finger"/>
    <drake:member link="robotiq_tcp"/>
    <drake:ignored_collision_filter_group name="robotiq_gripper"/>
  </drake:collision_filter_group>
</robot>
