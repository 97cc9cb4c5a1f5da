cmake_minimum_required(VERSION 3.8)
project(physreflect_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

# The PyPI ROS wheels export *__rosidl_generator_py targets whose include dirs point at the wheel
# builder's Python (/opt/python/...), which breaks the generate step. Point them at ours. Harmless
# in a normal ROS install, where the paths are already right.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module NumPy)
get_directory_property(_imported IMPORTED_TARGETS)
foreach(_t IN LISTS _imported)
  if(_t MATCHES "__rosidl_generator_py$")
    set_target_properties(${_t} PROPERTIES
      INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
  endif()
endforeach()

set(msg_files
  "msg/AbstractState.msg"
  "msg/ActionSegment.msg"
  "msg/ArmObservation.msg"
  "msg/CandidateSet.msg"
  "msg/EnergyReport.msg"
  "msg/EpisodeCommand.msg"
  "msg/EpisodeStatus.msg"
  "msg/Guidance.msg"
  "msg/ResampleRequest.msg"
  "msg/StepReport.msg"
  "msg/Transition.msg"
)

rosidl_generate_interfaces(${PROJECT_NAME}
  ${msg_files}
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
