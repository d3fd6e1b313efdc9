# Included into every CMake project colcon configures here (see colcon.meta).
#
# The ROS 2 Jazzy PyPI wheels export CMake targets whose include directories name the wheel
# build machine's interpreter (/opt/python/cp311-cp311/...). Those paths do not exist on our
# machines, so at the end of configuration we rewrite them to this interpreter's include
# directories instead of creating the paths on disk.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)

function(recon_rewrite_wheel_include_dirs)
  get_property(_targets DIRECTORY "${CMAKE_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  foreach(_target IN LISTS _targets)
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_fixed "")
    foreach(_dir IN LISTS _dirs)
      if(_dir MATCHES "^/opt/python/cp311-cp311/include/python3")
        list(APPEND _fixed ${Python3_INCLUDE_DIRS})
      elseif(_dir MATCHES "^/opt/python/cp311-cp311/.*numpy/_core/include")
        list(APPEND _fixed ${Python3_NumPy_INCLUDE_DIRS})
      else()
        list(APPEND _fixed "${_dir}")
      endif()
    endforeach()
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
  endforeach()
endfunction()

cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}" CALL recon_rewrite_wheel_include_dirs)
