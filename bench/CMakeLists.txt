
add_executable(bench_matmul bench_matmul.cpp)
target_link_libraries(bench_matmul PRIVATE loca::loca loca_fast_flags)
add_executable(bench_matmul_portable bench_matmul.cpp)
target_link_libraries(bench_matmul_portable PRIVATE loca::loca loca_project_flags)
target_compile_options(bench_matmul_portable PRIVATE -O3)
target_compile_definitions(bench_matmul_portable PRIVATE LOCA_BENCH_PORTABLE)


add_executable(bench_reacher bench_reacher.cpp)
target_link_libraries(bench_reacher PRIVATE loca::loca loca_fast_flags)
if(TARGET mujoco::mujoco)  # adds the line "mujoco physics steps/s: N"
  target_link_libraries(bench_reacher PRIVATE mujoco::mujoco)
  target_compile_definitions(bench_reacher PRIVATE LOCA_HAVE_MUJOCO)
endif()

add_executable(bench_nn bench_nn.cpp)
target_link_libraries(bench_nn PRIVATE loca::loca loca_fast_flags)

add_executable(bench_planet bench_planet.cpp)
target_link_libraries(bench_planet PRIVATE loca::loca loca_fast_flags)

add_executable(bench_dreamer bench_dreamer.cpp)
target_link_libraries(bench_dreamer PRIVATE loca::loca loca_fast_flags)

if(UNIX)  # forks, so that the load's peak memory is its own
  add_executable(bench_state bench_state.cpp)
  target_link_libraries(bench_state PRIVATE loca::loca loca_fast_flags)
endif()

add_executable(bench_nonlinear bench_nonlinear.cpp)
target_link_libraries(bench_nonlinear PRIVATE loca::loca loca_fast_flags)
target_include_directories(bench_nonlinear PRIVATE ${PROJECT_SOURCE_DIR}/examples/driver)  # cli.hpp

# The two benchmarks of whole studies use the driver's studies (examples/driver/).
if(TARGET loca_studies)
  add_executable(bench_tabular bench_tabular.cpp)
  target_link_libraries(bench_tabular PRIVATE loca_studies loca_fast_flags)
  add_executable(bench_linear bench_linear.cpp)
  target_link_libraries(bench_linear PRIVATE loca_studies loca_fast_flags)
endif()
