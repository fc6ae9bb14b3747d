# Top-level build: the hand-written runtime and its C tests, a generated controller
# (NHMPC_BUILD_DIR, made by `nhcodegen build`) and the examples linked against it.
#   cmake -S . -B build/cmake -DNHMPC_BUILD_DIR=build/nhmpc && cmake --build build/cmake && ctest --test-dir build/cmake
cmake_minimum_required(VERSION 3.13)
project(nhcodegen C CXX)
enable_testing()

set(NHMPC_C_FLAGS -O2 -Wall -Wextra -Werror -pedantic)

add_library(nhmpc_runtime STATIC c_runtime/nhmpc_runtime.c c_runtime/nhmpc_kkt.c)
set_target_properties(nhmpc_runtime PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF POSITION_INDEPENDENT_CODE ON)
target_compile_options(nhmpc_runtime PRIVATE ${NHMPC_C_FLAGS})
target_include_directories(nhmpc_runtime PUBLIC c_runtime)
target_link_libraries(nhmpc_runtime PUBLIC m)

add_executable(test_runtime tests/c/test_runtime.c)
set_target_properties(test_runtime PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_options(test_runtime PRIVATE ${NHMPC_C_FLAGS})
target_link_libraries(test_runtime PRIVATE nhmpc_runtime)
add_test(NAME runtime COMMAND test_runtime)

add_executable(test_kkt tests/c/test_kkt.c)
set_target_properties(test_kkt PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_options(test_kkt PRIVATE ${NHMPC_C_FLAGS})
target_link_libraries(test_kkt PRIVATE nhmpc_runtime)
add_test(NAME kkt_solver COMMAND test_kkt)

set(NHMPC_BUILD_DIR "" CACHE PATH "a directory made by nhcodegen build")
if(NHMPC_BUILD_DIR)
    get_filename_component(NHMPC_BUILD_DIR "${NHMPC_BUILD_DIR}" ABSOLUTE)
    add_subdirectory(${NHMPC_BUILD_DIR} nhmpc)   # the generated tree's own CMakeLists.txt: target nhmpc
    add_test(NAME generated_closed_loop COMMAND main_nhmpc)
    add_subdirectory(examples/firmware)
    add_test(NAME firmware_pendulum COMMAND firmware_pendulum)
endif()
