# agrinav_msgs: AgriNav's message definitions for ROS 2 (colcon build --packages-select agrinav_msgs).
# msg/ is a link to src/agrinav/msgs/msg, the one place these definitions live.
cmake_minimum_required(VERSION 3.8)
project(agrinav_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/RowLine.msg"
  "msg/CropRowState.msg"
  "msg/RowCenterline.msg"
  "msg/GnssStatus.msg"
  "msg/NavigationStatus.msg"
  "msg/SprayCommand.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
