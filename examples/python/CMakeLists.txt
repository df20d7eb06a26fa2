# The Python module `loca` (pybind11): the three environments with the Gymnasium API and the
# protocol for agents written in Python. A package folder in the build tree,
#     <build>/examples/python/loca/{__init__.py, spaces.py, vector.py, testing.py, _loca.*.so},
# used with PYTHONPATH=<build>/examples/python. The Python files are in package/ (a folder named
# loca here would shadow the built package for the scripts beside it).
#
# Built against /usr/bin/python3 by default (Debian's interpreter, which python3-numpy and
# python3-pytest serve); another interpreter with -DPython3_EXECUTABLE=... .
if(LOCA_SANITIZE)
  # A module built with -fsanitize=address cannot be loaded into an interpreter that was not: the
  # sanitizer's runtime must come first in the process. The sanitized build leaves it out.
  message(STATUS "loca: LOCA_SANITIZE is set: the Python module is not built")
  return()
endif()

if(NOT DEFINED Python3_EXECUTABLE AND EXISTS /usr/bin/python3)
  set(Python3_EXECUTABLE /usr/bin/python3 CACHE FILEPATH "The Python interpreter the module is built for")
endif()
find_package(Python3 3.8 COMPONENTS Interpreter Development.Module QUIET)
if(Python3_FOUND)
  set(PYBIND11_FINDPYTHON ON)  # pybind11 takes the Python3 found above
  find_package(pybind11 2.6 CONFIG QUIET)
endif()
if(NOT Python3_FOUND OR NOT pybind11_FOUND)
  message(STATUS "loca: pybind11 or Python 3's headers not found: the Python module is not built "
                 "(Debian: pybind11-dev python3-dev)")
  return()
endif()
message(STATUS "loca: Python module for ${Python3_EXECUTABLE} (Python ${Python3_VERSION}, pybind11 ${pybind11_VERSION})")

# NO_EXTRAS: no link-time optimisation (the module is compiled once) and no stripping.
pybind11_add_module(loca_python MODULE NO_EXTRAS module.cpp envs.cpp protocol.cpp testing.cpp)
# Built as the examples are (-O3; -march=native with LOCA_NATIVE, which makes the pixels 1.6x
# faster on AVX-512: turn it off for a module that must load on other processors), but never
# fusing a * b + c into one rounding: Python rounds every operation, so an agent written in Python
# reproduces its C++ twin only where the C++ side does too (with fused multiply-adds, the tabular
# Q-learning of loca.testing leaves its Python twin's curve from step 1,000 on).
target_link_libraries(loca_python PRIVATE loca::loca loca_fast_flags)
target_compile_options(loca_python PRIVATE -ffp-contract=off)
set(_loca_package ${CMAKE_CURRENT_BINARY_DIR}/loca)
set_target_properties(loca_python PROPERTIES OUTPUT_NAME _loca LIBRARY_OUTPUT_DIRECTORY ${_loca_package})
# The package's Python files, copied into the build tree (an edit re-runs the configuration).
foreach(_file __init__.py spaces.py vector.py testing.py)
  configure_file(package/${_file} ${_loca_package}/${_file} COPYONLY)
endforeach()

# Tests, the example's quick form and the benchmark, when the interpreter has NumPy and pytest.
if(LOCA_BUILD_TESTS)
  execute_process(COMMAND ${Python3_EXECUTABLE} -c "import numpy, pytest" RESULT_VARIABLE _loca_py_missing
                  OUTPUT_QUIET ERROR_QUIET)
  if(_loca_py_missing)
    message(STATUS "loca: ${Python3_EXECUTABLE} lacks NumPy or pytest: the Python tests are not run "
                   "(Debian: python3-numpy python3-pytest)")
    return()
  endif()
  set(_loca_py_env PYTHONPATH=${CMAKE_CURRENT_BINARY_DIR} PYTHONDONTWRITEBYTECODE=1)
  add_test(NAME python COMMAND ${Python3_EXECUTABLE} -m pytest -q -p no:cacheprovider ${CMAKE_CURRENT_SOURCE_DIR}/tests)
  add_test(NAME python_example COMMAND ${Python3_EXECUTABLE} ${CMAKE_CURRENT_SOURCE_DIR}/example.py --quick
                                       --frames ${CMAKE_CURRENT_BINARY_DIR}/frames)
  add_test(NAME python_bench COMMAND ${Python3_EXECUTABLE} ${CMAKE_CURRENT_SOURCE_DIR}/bench.py --seconds 0.1)
  set_tests_properties(python python_example python_bench PROPERTIES ENVIRONMENT "${_loca_py_env}")
  # Q-learning is near-optimal in phase 1 and not in phase 2 (non-adaptive), with the curves of its
  # C++ twin; the other two print their verdicts.
  set(_line "[^\n]*\n")
  set_tests_properties(python_example PROPERTIES PASS_REGULAR_EXPRESSION
    "GridWorldLoCA${_line}${_line}  phase 1 \\(A\\): 0\\.9[^\n]*-> non-adaptive${_line}[^\n]*identical curves\nMountainCarLoCA${_line}${_line}[^\n]*-> [a-z -]+\nReacherLoCA from pixels: frames \\(64, 64, 3\\) uint8${_line}ReacherLoCA${_line}${_line}[^\n]*-> [a-z -]+")
  # The figures through the last ('.' matches newlines in CMake's expressions).
  set_tests_properties(python_bench PROPERTIES PASS_REGULAR_EXPRESSION
    "reacher state, Python env\\.step: [0-9]+ steps/s.*with the agent in C\\+\\+: [0-9]+ training steps/s")
  set_tests_properties(python python_example python_bench PROPERTIES TIMEOUT 120)
endif()
