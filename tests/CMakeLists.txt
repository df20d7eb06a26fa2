find_package(doctest QUIET)
if(NOT doctest_FOUND AND LOCA_FETCH_DEPENDENCIES)
  include(FetchContent)
  FetchContent_Declare(doctest GIT_REPOSITORY https://github.com/doctest/doctest.git GIT_TAG v2.4.11 GIT_SHALLOW TRUE)
  FetchContent_MakeAvailable(doctest)
  set(doctest_FOUND TRUE)
endif()
if(NOT doctest_FOUND)
  message(FATAL_ERROR "loca: doctest was not found. On Debian or Ubuntu: apt-get install doctest-dev "
                      "(or -DLOCA_FETCH_DEPENDENCIES=ON with internet access, or -DLOCA_BUILD_TESTS=OFF).")
endif()

# doctest's main, compiled once for every test program.
add_library(loca_doctest_main OBJECT main.cpp)
target_link_libraries(loca_doctest_main PRIVATE doctest::doctest loca_project_flags)

# The driver's studies, built with the tests' flags for the tests that exercise them.
add_library(loca_studies_for_tests STATIC ${PROJECT_SOURCE_DIR}/examples/driver/studies.cpp
                                          ${PROJECT_SOURCE_DIR}/examples/driver/reacher_study.cpp)
target_link_libraries(loca_studies_for_tests PUBLIC loca::loca PRIVATE loca_project_flags)
target_include_directories(loca_studies_for_tests PUBLIC ${PROJECT_SOURCE_DIR}/examples/driver)
target_compile_options(loca_studies_for_tests PRIVATE $<$<NOT:$<CONFIG:Debug>>:-O2>)

add_executable(loca_tests $<TARGET_OBJECTS:loca_doctest_main> test_rng.cpp test_gridworld.cpp test_tabular.cpp test_protocol.cpp test_io.cpp
                          test_mountaincar.cpp test_sweep.cpp test_reacher.cpp test_nn.cpp test_layer_product.cpp test_nonlinear.cpp
                          test_odr_a.cpp test_odr_b.cpp test_header.cpp test_metrics.cpp test_exploration.cpp)
target_link_libraries(loca_tests PRIVATE loca_studies_for_tests doctest::doctest loca_project_flags)
target_compile_options(loca_tests PRIVATE $<$<NOT:$<CONFIG:Debug>>:-O2>)
target_compile_definitions(loca_tests PRIVATE LOCA_REACHER_REFERENCE_DIR="${CMAKE_CURRENT_SOURCE_DIR}/data/reacher"
                                             LOCA_HEADER_PATH="${PROJECT_SOURCE_DIR}/loca.hpp")
add_test(NAME unit COMMAND loca_tests)

# Mlp's layer product must round as Eigen's product does, and which rounding that is depends on
# the instruction set: with LOCA_NATIVE its test runs once more, built as the driver is.
if(LOCA_NATIVE)
  add_executable(loca_native_tests $<TARGET_OBJECTS:loca_doctest_main> test_layer_product.cpp)
  target_link_libraries(loca_native_tests PRIVATE loca::loca doctest::doctest loca_fast_flags)
  add_test(NAME native COMMAND loca_native_tests)
endif()

# PlaNet: the RSSM, the CEM planner, replay, resume (its own program: it builds in parallel).
add_executable(loca_planet_tests $<TARGET_OBJECTS:loca_doctest_main> test_planet.cpp)
target_link_libraries(loca_planet_tests PRIVATE loca_studies_for_tests doctest::doctest loca_project_flags)
target_compile_options(loca_planet_tests PRIVATE $<$<NOT:$<CONFIG:Debug>>:-O2>)
add_test(NAME planet COMMAND loca_planet_tests)

# DreamerV2: the categorical RSSM, the actor and critic in imagination, replay, resume.
add_executable(loca_dreamer_tests $<TARGET_OBJECTS:loca_doctest_main> test_dreamer.cpp)
target_link_libraries(loca_dreamer_tests PRIVATE loca::loca doctest::doctest loca_project_flags)
target_compile_options(loca_dreamer_tests PRIVATE $<$<NOT:$<CONFIG:Debug>>:-O2>)
add_test(NAME dreamer COMMAND loca_dreamer_tests)

# The documents' C++ blocks, compiled by this build's compiler (tests/test_docs.cpp).
add_executable(loca_docs_tests $<TARGET_OBJECTS:loca_doctest_main> test_docs.cpp)
target_link_libraries(loca_docs_tests PRIVATE doctest::doctest loca_project_flags)
target_compile_features(loca_docs_tests PRIVATE cxx_std_20)
file(MAKE_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}/tmp)
target_compile_definitions(loca_docs_tests PRIVATE LOCA_SOURCE_DIR="${PROJECT_SOURCE_DIR}" LOCA_CXX="${CMAKE_CXX_COMPILER}"
  "LOCA_CXX_FLAGS=\"${CMAKE_CXX_FLAGS} -std=c++20 -I${PROJECT_SOURCE_DIR} -isystem $<JOIN:$<TARGET_PROPERTY:Eigen3::Eigen,INTERFACE_INCLUDE_DIRECTORIES>, -isystem >\""
  LOCA_TEST_TMPDIR="${CMAKE_CURRENT_BINARY_DIR}/tmp")
add_test(NAME docs COMMAND loca_docs_tests)

# The `loca reacher` subcommands, called in-process.
add_executable(loca_reacher_cli_tests $<TARGET_OBJECTS:loca_doctest_main> test_reacher_cli.cpp)
target_link_libraries(loca_reacher_cli_tests PRIVATE loca::loca doctest::doctest loca_project_flags)
target_include_directories(loca_reacher_cli_tests PRIVATE ${PROJECT_SOURCE_DIR}/examples/driver)
target_compile_options(loca_reacher_cli_tests PRIVATE $<$<NOT:$<CONFIG:Debug>>:-O2>)
add_test(NAME reacher_cli COMMAND loca_reacher_cli_tests)

# The reacher's physics against MuJoCo itself, only where MuJoCo is found (test-only oracle).
if(TARGET mujoco::mujoco)
  add_executable(loca_mujoco_tests $<TARGET_OBJECTS:loca_doctest_main> test_reacher_mujoco.cpp)
  target_link_libraries(loca_mujoco_tests PRIVATE loca::loca doctest::doctest mujoco::mujoco loca_project_flags)
  target_compile_options(loca_mujoco_tests PRIVATE $<$<NOT:$<CONFIG:Debug>>:-O2>)
  add_test(NAME mujoco COMMAND loca_mujoco_tests)
endif()

if(TARGET loca)
  add_executable(loca_cli_tests $<TARGET_OBJECTS:loca_doctest_main> test_cli.cpp)
  target_link_libraries(loca_cli_tests PRIVATE doctest::doctest loca_project_flags)
  # It does not link loca::loca (it runs the driver), but includes the driver's cli.hpp (C++17 and up).
  target_compile_features(loca_cli_tests PRIVATE cxx_std_20)
  file(MAKE_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}/tmp)
  target_compile_definitions(loca_cli_tests PRIVATE LOCA_DRIVER="$<TARGET_FILE:loca>"
                                                    LOCA_TEST_TMPDIR="${CMAKE_CURRENT_BINARY_DIR}/tmp")
  add_dependencies(loca_cli_tests loca)
  add_test(NAME cli COMMAND loca_cli_tests)
  add_executable(loca_sweep_tests $<TARGET_OBJECTS:loca_doctest_main> test_sweep_cli.cpp)
  target_link_libraries(loca_sweep_tests PRIVATE loca_studies_for_tests doctest::doctest loca_project_flags)
  target_compile_definitions(loca_sweep_tests PRIVATE LOCA_DRIVER="$<TARGET_FILE:loca>"
                                                      LOCA_TEST_TMPDIR="${CMAKE_CURRENT_BINARY_DIR}/tmp")
  add_dependencies(loca_sweep_tests loca)
  add_test(NAME sweep COMMAND loca_sweep_tests)
  add_executable(loca_planet_cli_tests $<TARGET_OBJECTS:loca_doctest_main> test_planet_cli.cpp)
  target_link_libraries(loca_planet_cli_tests PRIVATE doctest::doctest loca_project_flags)
  target_compile_features(loca_planet_cli_tests PRIVATE cxx_std_20)
  target_compile_definitions(loca_planet_cli_tests PRIVATE LOCA_DRIVER="$<TARGET_FILE:loca>"
                                                           LOCA_TEST_TMPDIR="${CMAKE_CURRENT_BINARY_DIR}/tmp")
  add_dependencies(loca_planet_cli_tests loca)
  add_test(NAME planet_cli COMMAND loca_planet_cli_tests)
  add_test(NAME teaching_example COMMAND teaching_example)
  # mb-1-r is near-optimal (>= 90 %) at the end of every phase and adaptive; the example's
  # Q-learning is near-optimal in phase 1, not in phase 2 (below 90 %), so non-adaptive. No phase
  # may end above 105 % of the exact optimum: the 5 evaluations of 100 episodes a phase's end
  # averages have a standard error of about 2 % of it, so more is a bug, not luck.
  set(_near "(9[0-9]|10[0-5])% of optimal")
  set_tests_properties(teaching_example PROPERTIES PASS_REGULAR_EXPRESSION
                       "mb-1-r +phase 1: +${_near} +phase 2: +${_near} +phase 3: +${_near} +-> adaptive\nQ-learning +phase 1: +${_near} +phase 2: +[1-8]?[0-9]% of optimal +phase 3: +[0-9]+% of optimal +-> non-adaptive")
endif()

add_test(NAME installed_package
         COMMAND ${CMAKE_COMMAND} -DBUILD_DIR=${PROJECT_BINARY_DIR} -DSOURCE_DIR=${PROJECT_SOURCE_DIR}
                 -DWORK_DIR=${CMAKE_CURRENT_BINARY_DIR}/consumer -DCXX=${CMAKE_CXX_COMPILER}
                 -P ${CMAKE_CURRENT_SOURCE_DIR}/consumer.cmake)
