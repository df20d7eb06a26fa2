cmake_minimum_required(VERSION 3.20)
project(loca VERSION 0.1.0 DESCRIPTION "The LoCA adaptivity benchmark in one header" LANGUAGES CXX)

# -- options -----------------------------------------------------------------------------------
if(CMAKE_SOURCE_DIR STREQUAL PROJECT_SOURCE_DIR)
  set(LOCA_TOP_LEVEL ON)
else()
  set(LOCA_TOP_LEVEL OFF)
endif()
option(LOCA_BUILD_TESTS "Build the doctest suite" ${LOCA_TOP_LEVEL})
option(LOCA_BUILD_EXAMPLES "Build the examples and the loca driver" ${LOCA_TOP_LEVEL})
option(LOCA_BUILD_BENCH "Build the benchmarks" ${LOCA_TOP_LEVEL})
option(LOCA_BUILD_PYTHON "Build the Python module (examples/python/) when pybind11 and Python 3 are found" ${LOCA_TOP_LEVEL})
option(LOCA_NATIVE "Build examples and benchmarks for this machine's processor (-march=native); off for packaging" ON)
option(LOCA_WERROR "Treat warnings in the project's own code as errors" OFF)
set(LOCA_SANITIZE "" CACHE STRING "Sanitizers for tests, examples and benchmarks, e.g. address,undefined")
option(LOCA_FETCH_DEPENDENCIES "Download Eigen and doctest with FetchContent when they are not installed" OFF)

if(LOCA_TOP_LEVEL AND NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
  message(STATUS "loca: no build type given, using Release")
endif()

set(CMAKE_CXX_EXTENSIONS OFF)  # -std=c++20, not gnu++20, for the project's own programs

# -- dependencies ------------------------------------------------------------------------------
find_package(Threads REQUIRED)
find_package(Eigen3 NO_MODULE QUIET)
if(NOT Eigen3_FOUND AND LOCA_FETCH_DEPENDENCIES)
  include(FetchContent)
  FetchContent_Declare(eigen GIT_REPOSITORY https://gitlab.com/libeigen/eigen.git GIT_TAG 3.4.0 GIT_SHALLOW TRUE)
  set(EIGEN_BUILD_DOC OFF CACHE BOOL "" FORCE)
  set(BUILD_TESTING_SAVED ${BUILD_TESTING})
  set(BUILD_TESTING OFF)
  FetchContent_MakeAvailable(eigen)
  set(BUILD_TESTING ${BUILD_TESTING_SAVED})
  set(Eigen3_VERSION 3.4.0)
  set(Eigen3_FOUND TRUE)
endif()
if(NOT Eigen3_FOUND)
  message(FATAL_ERROR "loca: Eigen 3.4 or newer was not found. On Debian or Ubuntu: apt-get install libeigen3-dev "
                      "(or configure with -DLOCA_FETCH_DEPENDENCIES=ON on a machine with internet access).")
endif()
# Eigen 3.4's package version file accepts any newer request and 5.x's only its own major
# version, so the version is checked here rather than in find_package.
if(DEFINED Eigen3_VERSION AND Eigen3_VERSION VERSION_LESS 3.4)
  message(FATAL_ERROR "loca: Eigen ${Eigen3_VERSION} is too old; 3.4 or newer is needed (Debian: libeigen3-dev)")
endif()
message(STATUS "loca: Eigen ${Eigen3_VERSION}")

# MuJoCo is a test-only oracle (the reacher's physics is compared with it) and the reference of
# bench_reacher; the library never uses it. Found once here so that tests/ and bench/ both see it.
if(LOCA_BUILD_TESTS OR LOCA_BUILD_BENCH)
  find_package(mujoco QUIET)
  if(TARGET mujoco::mujoco)
    # Debian's libmujoco-dev 2.2.2 exports /usr/include/libqhull_r/ as an include directory, a
    # directory of its build dependencies that need not be installed; CMake refuses targets with
    # missing include directories, so keep only those that exist.
    get_target_property(_loca_mujoco_includes mujoco::mujoco INTERFACE_INCLUDE_DIRECTORIES)
    set(_loca_existing "")
    foreach(_dir IN LISTS _loca_mujoco_includes)
      if(EXISTS "${_dir}")
        list(APPEND _loca_existing "${_dir}")
      endif()
    endforeach()
    set_target_properties(mujoco::mujoco PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_loca_existing}")
    message(STATUS "loca: MuJoCo ${mujoco_VERSION} found: the reacher's physics is tested against it")
  else()
    message(STATUS "loca: MuJoCo not found: the reacher's comparison with it is not built (Debian: libmujoco-dev)")
  endif()
endif()

# -- the library -------------------------------------------------------------------------------
# The header's target is loca::loca (exported as such); the name `loca` is the driver's, so that
# `cmake --build build --target loca` builds the program and nothing else.
add_library(loca_header INTERFACE)
add_library(loca::loca ALIAS loca_header)
set_target_properties(loca_header PROPERTIES EXPORT_NAME loca)
target_include_directories(loca_header INTERFACE $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}> $<INSTALL_INTERFACE:include>)
target_compile_features(loca_header INTERFACE cxx_std_20)
target_link_libraries(loca_header INTERFACE Eigen3::Eigen Threads::Threads)

# Flags for the project's own programs (not propagated to users of loca::loca).
add_library(loca_project_flags INTERFACE)
target_compile_options(loca_project_flags INTERFACE -Wall -Wextra -Wpedantic $<$<BOOL:${LOCA_WERROR}>:-Werror>)
if(LOCA_SANITIZE)
  target_compile_options(loca_project_flags INTERFACE -fsanitize=${LOCA_SANITIZE} -fno-sanitize-recover=all
                                                      -fno-omit-frame-pointer)
  target_link_options(loca_project_flags INTERFACE -fsanitize=${LOCA_SANITIZE})
endif()
add_library(loca_fast_flags INTERFACE)  # examples and benchmarks
target_link_libraries(loca_fast_flags INTERFACE loca_project_flags)
target_compile_options(loca_fast_flags INTERFACE $<$<NOT:$<CONFIG:Debug>>:-O3> $<$<BOOL:${LOCA_NATIVE}>:-march=native>)
# GCC 12's middle end warns inside Eigen's headers in native builds (system headers do not shield
# warnings raised after inlining), silenced for native builds with GCC 12 only:
# - with AVX-512, its intrinsic headers trip -W(maybe-)uninitialized once inlined into Eigen's
#   kernels (GCC bug 105593, fixed in GCC 13);
# - with AVX2 (seen on AMD Zen 3, -march=znver3), a constant-propagated clone of Eigen's row-major
#   matrix-vector kernel (the one-column case of W^T * delta) gets -Waggressive-loop-optimizations
#   ("iteration 4611686018427387903 invokes undefined behavior") on its remainder loop over the
#   columns: only a matrix of 2^62 columns would get there.
if(LOCA_NATIVE AND CMAKE_CXX_COMPILER_ID STREQUAL "GNU" AND CMAKE_CXX_COMPILER_VERSION VERSION_LESS 13)
  target_compile_options(loca_fast_flags INTERFACE -Wno-maybe-uninitialized -Wno-uninitialized
                                                   -Wno-aggressive-loop-optimizations)
endif()

# -- install and package configuration ----------------------------------------------------------
include(GNUInstallDirs)
include(CMakePackageConfigHelpers)
install(FILES loca.hpp DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(TARGETS loca_header EXPORT locaTargets)
install(EXPORT locaTargets NAMESPACE loca:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/loca)
file(WRITE ${PROJECT_BINARY_DIR}/locaConfig.cmake.in [=[
@PACKAGE_INIT@

include(CMakeFindDependencyMacro)
find_dependency(Threads)
find_dependency(Eigen3 NO_MODULE)
if(Eigen3_VERSION VERSION_LESS 3.4)
  set(loca_FOUND FALSE)
  set(loca_NOT_FOUND_MESSAGE "loca needs Eigen 3.4 or newer, found ${Eigen3_VERSION} (Debian: libeigen3-dev)")
  return()
endif()
include("${CMAKE_CURRENT_LIST_DIR}/locaTargets.cmake")
check_required_components(loca)
]=])
configure_package_config_file(${PROJECT_BINARY_DIR}/locaConfig.cmake.in ${PROJECT_BINARY_DIR}/locaConfig.cmake
                              INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/loca)
write_basic_package_version_file(${PROJECT_BINARY_DIR}/locaConfigVersion.cmake COMPATIBILITY SameMinorVersion
                                 ARCH_INDEPENDENT)
install(FILES ${PROJECT_BINARY_DIR}/locaConfig.cmake ${PROJECT_BINARY_DIR}/locaConfigVersion.cmake
        DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/loca)

# -- programs ----------------------------------------------------------------------------------
if(LOCA_BUILD_EXAMPLES)
  add_subdirectory(examples)
endif()
if(LOCA_BUILD_BENCH)
  add_subdirectory(bench)
endif()
if(LOCA_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
# After tests/ so that its tests join the suite; it finds pybind11 itself and says when it is not
# built (pybind11 missing, or LOCA_SANITIZE set).
if(LOCA_BUILD_PYTHON)
  add_subdirectory(examples/python)
endif()
