add_executable(loca_driver loca.cpp)
set_target_properties(loca_driver PROPERTIES OUTPUT_NAME loca)
target_link_libraries(loca_driver PRIVATE loca::loca loca_fast_flags)

add_executable(teaching_example teaching_example.cpp)
target_link_libraries(teaching_example PRIVATE loca::loca loca_fast_flags)
