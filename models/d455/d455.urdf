<?xml version="1.0"?>
<!--
Intel RealSense D455 depth camera, for Drake.

Geometry from IntelRealSense/realsense-ros
realsense2_description/urdf/_d455.urdf.xacro, summarised in
/work/shared/facts/hardware.md section 5; the frames mirror that file:

  d455_bottom_screw   the 1/4-20 tripod screw on the case bottom; this is the
                      face that bolts to camera_stand_top (weld it there).
  d455_link           ROS camera_link: x forward (the looking direction),
                      y left, z up; origin on the depth (infra1) imager's
                      zero-depth plane, 4.55 mm behind the front glass, at
                      (0.01125, 0.0475, 0.0145) from the bottom screw.
  d455_color_optical  the colour imager, 0.059 m to the right of d455_link
                      (y = -0.059, realsense-ros d455_cam_depth_to_color_
                      offset), in the optical convention: rpy (-pi/2, 0,
                      -pi/2) from d455_link, so z looks forward, x points
                      right and y down. Put Drake's colour camera here.

Relative to the case centre the colour imager sits at y = -0.0115 (the
case centre is 0.0475 to the right of the depth imager).

Case: 0.124 wide (y) x 0.029 high (z) x 0.026 deep (x), the realsense-ros
box; mass 0.072 kg, which realsense-ros flags as "not reliable"; the inertia
here is the solid box's, not the (implausible) one in that file.

Rendering: the front glass lies 4.55 to 5.55 mm in front of the imagers, so
a camera at d455_color_optical must clip nearer than 6 mm (Drake's
CameraConfig default near plane, 0.01 m, does).
-->
<robot name="d455" xmlns:drake="http://drake.mit.edu">

  <material name="d455_aluminium"><color rgba="0.70 0.71 0.73 1"/></material>
  <material name="d455_glass"><color rgba="0.04 0.04 0.06 1"/></material>
  <material name="d455_lens"><color rgba="0.12 0.12 0.16 1"/></material>

  <link name="d455_bottom_screw"/>

  <joint name="d455_link_joint" type="fixed">
    <origin xyz="0.01125 0.0475 0.0145" rpy="0 0 0"/>
    <parent link="d455_bottom_screw"/>
    <child link="d455_link"/>
  </joint>

  <link name="d455_link">
    <inertial>
      <!-- Solid box 0.026 x 0.124 x 0.029 m of 0.072 kg, about its centre:
           Ixx = m (0.124^2 + 0.029^2) / 12, etc. -->
      <origin xyz="-0.00845 -0.0475 0" rpy="0 0 0"/>
      <mass value="0.072"/>
      <inertia ixx="9.730e-5" ixy="0" ixz="0" iyy="9.10e-6" iyz="0" izz="9.631e-5"/>
    </inertial>
    <!-- Case centre: x = 0.00455 - 0.026 / 2 = -0.00845 (front face on the
         glass), y = -0.0475 (centre between the two infrared imagers). -->
    <visual>
      <origin xyz="-0.00845 -0.0475 0" rpy="0 0 0"/>
      <geometry><box size="0.026 0.124 0.029"/></geometry>
      <material name="d455_aluminium"/>
    </visual>
    <visual>
      <!-- The black front glass, 1 mm proud of the case front. -->
      <origin xyz="0.00505 -0.0475 0" rpy="0 0 0"/>
      <geometry><box size="0.001 0.112 0.021"/></geometry>
      <material name="d455_glass"/>
    </visual>
    <!-- Lens rings behind the glass: infra1 (y 0), colour (y -0.059),
         infra2 (y -0.095). -->
    <visual>
      <origin xyz="0.00555 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.0055" length="0.0004"/></geometry>
      <material name="d455_lens"/>
    </visual>
    <visual>
      <origin xyz="0.00555 -0.059 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.0055" length="0.0004"/></geometry>
      <material name="d455_lens"/>
    </visual>
    <visual>
      <origin xyz="0.00555 -0.095 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.0055" length="0.0004"/></geometry>
      <material name="d455_lens"/>
    </visual>
    <collision>
      <origin xyz="-0.00795 -0.0475 0" rpy="0 0 0"/>
      <geometry><box size="0.027 0.124 0.029"/></geometry>
    </collision>
  </link>

  <joint name="d455_color_optical_joint" type="fixed">
    <origin xyz="0 -0.059 0" rpy="-1.5707963267948966 0 -1.5707963267948966"/>
    <parent link="d455_link"/>
    <child link="d455_color_optical"/>
  </joint>
  <link name="d455_color_optical"/>
</robot>
