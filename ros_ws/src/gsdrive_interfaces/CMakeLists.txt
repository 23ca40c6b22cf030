cmake_minimum_required(VERSION 3.16)
project(gsdrive_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/AgentDetection.msg"
  "msg/AgentDetectionArray.msg"
  "msg/MultiModeTrajectory.msg"
  "msg/AnchorAction.msg"
  "msg/CameraExtrinsic.msg"
  "msg/CameraRig.msg"
  "msg/StepInfo.msg"
  "srv/Reset.srv"
  "srv/Step.srv"
  "srv/Snapshot.srv"
  "srv/Restore.srv"
  "srv/Probe.srv"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs sensor_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
