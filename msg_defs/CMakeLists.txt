cmake_minimum_required(VERSION 3.16)
project(recon_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(nav_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/CameraModel.msg"
  "msg/ViewpointArray.msg"
  "msg/ProxyMesh.msg"
  "msg/SamplePoints.msg"
  "msg/ReconstructabilityMap.msg"
  "srv/PredictReconstructability.srv"
  "action/PlanAcquisition.action"
  "action/ExecuteMission.action"
  "action/ReplanMission.action"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs nav_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
