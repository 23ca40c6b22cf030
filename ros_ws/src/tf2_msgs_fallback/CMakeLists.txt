cmake_minimum_required(VERSION 3.16)
project(tf2_msgs)

# A real ROS 2 install has the full tf2_msgs (TF2Error, FrameGraph, LookupTransform...):
# then this fallback builds and installs nothing, so it cannot shadow it. Our own earlier
# install (under CMAKE_INSTALL_PREFIX) does not count.
set(_gsd_found "")
string(REPLACE ":" ";" _gsd_prefixes "$ENV{AMENT_PREFIX_PATH}:$ENV{CMAKE_PREFIX_PATH}")
foreach(_prefix IN LISTS _gsd_prefixes CMAKE_PREFIX_PATH)
  if(EXISTS "${_prefix}/share/tf2_msgs/cmake/tf2_msgsConfig.cmake")
    string(FIND "${_prefix}" "${CMAKE_INSTALL_PREFIX}" _own)
    if(NOT _own EQUAL 0)
      set(_gsd_found "${_prefix}")
    endif()
  endif()
endforeach()
if(_gsd_found)
  message(STATUS "tf2_msgs is installed in ${_gsd_found}: the fallback builds nothing")
  return()
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
