cmake_minimum_required(VERSION 3.16)
project(vision_msgs)

# Message package built by SCAFusion's tools/build_interfaces.sh against the ROS 2 Jazzy
# wheels installed in the virtual environment (see interfaces/README.md).
find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/ObjectHypothesis.msg"
  "msg/ObjectHypothesisWithPose.msg"
  "msg/BoundingBox3D.msg"
  "msg/Detection3D.msg"
  "msg/Detection3DArray.msg"
  DEPENDENCIES builtin_interfaces geometry_msgs std_msgs
)

ament_export_dependencies(rosidl_default_runtime)

include("${CMAKE_CURRENT_SOURCE_DIR}/../cmake/wheel_fixups.cmake")
scafusion_fix_wheel_include_dirs()

ament_package()
