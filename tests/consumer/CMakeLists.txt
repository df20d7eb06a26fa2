# A tiny project that uses an installed loca through find_package (run by tests/consumer.cmake).
cmake_minimum_required(VERSION 3.20)
project(loca_consumer LANGUAGES CXX)
find_package(loca 0.1 REQUIRED)
add_executable(consumer main.cpp)
target_link_libraries(consumer PRIVATE loca::loca)
