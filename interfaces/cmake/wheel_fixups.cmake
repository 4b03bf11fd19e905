# Repairs for building interface packages against the ROS 2 Jazzy PyPI wheels.
#
# The wheels were built in a manylinux image: the CMake exports of every
# <pkg>__rosidl_generator_py target name that image's Python and numpy include folders
# (/opt/python/cp311-cp311/...), which do not exist here, and CMake refuses to generate
# against an imported target with a missing include folder. This replaces each missing
# include folder of the imported targets by the include folders of the Python found here
# (and its numpy). Folders that exist are left alone, so on a normal ROS install this
# changes nothing.
function(scafusion_fix_wheel_include_dirs)
  find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module)
  execute_process(
    COMMAND "${Python3_EXECUTABLE}" -c "import numpy; print(numpy.get_include())"
    OUTPUT_VARIABLE _numpy_include OUTPUT_STRIP_TRAILING_WHITESPACE
    RESULT_VARIABLE _rc)
  if(NOT _rc EQUAL 0)
    message(FATAL_ERROR "numpy is needed by rosidl_generator_py (${Python3_EXECUTABLE})")
  endif()
  get_property(_targets DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}" PROPERTY IMPORTED_TARGETS)
  foreach(_t IN LISTS _targets)
    get_target_property(_dirs ${_t} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs)
      continue()
    endif()
    set(_fixed "")
    set(_changed FALSE)
    foreach(_d IN LISTS _dirs)
      if(_d MATCHES "^\\$<" OR EXISTS "${_d}")
        list(APPEND _fixed "${_d}")
      elseif(_d MATCHES "numpy")
        list(APPEND _fixed "${_numpy_include}")
        set(_changed TRUE)
      elseif(_d MATCHES "include/python")
        list(APPEND _fixed ${Python3_INCLUDE_DIRS})
        set(_changed TRUE)
      else()
        set(_changed TRUE)  # another missing folder: drop it
      endif()
    endforeach()
    if(_changed)
      list(REMOVE_DUPLICATES _fixed)
      set_target_properties(${_t} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
    endif()
  endforeach()
endfunction()
