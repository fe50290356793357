cmake_minimum_required(VERSION 3.16)
project(dynoslam_msgs C CXX)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/RangeBearing.msg"
  "msg/RangeBearingArray.msg"
  "msg/AgentState.msg"
  "msg/AgentStateArray.msg"
  "msg/PedestrianPrediction.msg"
  "msg/PredictionArray.msg"
  "msg/AgentHistory.msg"
  "msg/PlannerStatus.msg"
  "msg/CoverageRegions.msg"
  "srv/Predict.srv"
  DEPENDENCIES std_msgs geometry_msgs
)

# The ROS wheels on PyPI export their *__rosidl_generator_py targets with an include directory of the
# machine they were built on (/opt/python/...). CMake then fails its generate step although the build
# works. Drop such non-existent entries so that both this project's setup and colcon exit cleanly.
get_property(imported_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(target IN LISTS imported_targets)
  if(target MATCHES "__rosidl_generator_py$")
    get_target_property(include_dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
    if(include_dirs)
      list(FILTER include_dirs EXCLUDE REGEX "^/opt/python/")
      set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${include_dirs}")
    endif()
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
