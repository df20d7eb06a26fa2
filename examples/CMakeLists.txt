# The `loca` driver (driver/): its studies (studies.cpp, reacher_study.cpp) instantiate every agent
# with the protocol, compiled once here, not in every file that includes the library.
add_library(loca_studies STATIC driver/studies.cpp driver/reacher_study.cpp)
target_link_libraries(loca_studies PUBLIC loca::loca PRIVATE loca_fast_flags)
target_include_directories(loca_studies PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/driver)

add_executable(loca driver/main.cpp)
target_link_libraries(loca PRIVATE loca_studies loca_fast_flags)

add_executable(teaching_example teaching_example.cpp)
target_link_libraries(teaching_example PRIVATE loca::loca loca_fast_flags)
