# Top-level build: the hand-written runtime and its C tests, a generated controller
# (NHMPC_BUILD_DIR, made by `nhcodegen build`) and the examples linked against it.
#   cmake -S . -B build/cmake -DNHMPC_BUILD_DIR=build/nhmpc && cmake --build build/cmake && ctest --test-dir build/cmake
cmake_minimum_required(VERSION 3.13)
project(nhcodegen C CXX)
enable_testing()

set(NHMPC_C_FLAGS -O2 -Wall -Wextra -Werror -pedantic)
# IPOPT's compile flags from its pkg-config file; its link line is -lipopt alone (Debian's ipopt.pc
# lists IPOPT's private dependencies, e.g. -llapack, whose development links need not be installed)
find_package(PkgConfig REQUIRED)
pkg_check_modules(IPOPT REQUIRED ipopt)

# the runtime every generated controller links (a generated tree added below reuses this target)
add_library(nhmpc_runtime STATIC c_runtime/nhmpc_runtime.c c_runtime/nhmpc_kkt.c c_runtime/nhmpc_ipopt.cpp)
set_target_properties(nhmpc_runtime PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF POSITION_INDEPENDENT_CODE ON
    CXX_STANDARD 11 CXX_STANDARD_REQUIRED ON CXX_EXTENSIONS OFF)
target_compile_options(nhmpc_runtime PRIVATE $<$<COMPILE_LANGUAGE:C>:${NHMPC_C_FLAGS}> $<$<COMPILE_LANGUAGE:CXX>:-O2 -Wall -Wextra -Werror -pedantic>)
include(GNUInstallDirs)
target_include_directories(nhmpc_runtime PUBLIC $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/c_runtime>
    $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}/nhmpc>)
target_include_directories(nhmpc_runtime SYSTEM PUBLIC ${IPOPT_INCLUDE_DIRS})
target_compile_options(nhmpc_runtime PUBLIC ${IPOPT_CFLAGS_OTHER})
target_link_libraries(nhmpc_runtime PUBLIC ipopt stdc++ m ${CMAKE_DL_LIBS})

# `cmake --install` puts the runtime, its headers and a CMake package there: firmware says
# find_package(nhmpc) and links nhmpc::runtime; a generated tree added after it reuses that runtime
set_target_properties(nhmpc_runtime PROPERTIES EXPORT_NAME runtime)
install(TARGETS nhmpc_runtime EXPORT nhmpcTargets ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(FILES c_runtime/nhmpc_runtime.h c_runtime/nhmpc_ipopt.h c_runtime/nhmpc_kkt.h
    DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/nhmpc)
install(EXPORT nhmpcTargets NAMESPACE nhmpc:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/nhmpc)
include(CMakePackageConfigHelpers)
configure_package_config_file(cmake/nhmpcConfig.cmake.in ${CMAKE_CURRENT_BINARY_DIR}/nhmpcConfig.cmake
    INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/nhmpc)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/nhmpcConfig.cmake DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/nhmpc)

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
    # the firmware example is a cart-pole program: built only with a pendulum controller
    # (the generated header names its problem on its first line and defines NHMPC_NX, NHMPC_NU)
    file(STRINGS "${NHMPC_BUILD_DIR}/nhmpc.h" _nhmpc_header REGEX "for problem \"|^#define NHMPC_N[XU] ")
    string(REGEX MATCH "for problem \"([A-Za-z0-9_]+)\"" _match "${_nhmpc_header}")
    set(NHMPC_PROBLEM "${CMAKE_MATCH_1}")
    string(REGEX MATCH "#define NHMPC_NX ([0-9]+)" _match "${_nhmpc_header}")
    set(NHMPC_NX "${CMAKE_MATCH_1}")
    string(REGEX MATCH "#define NHMPC_NU ([0-9]+)" _match "${_nhmpc_header}")
    set(NHMPC_NU "${CMAKE_MATCH_1}")
    if(NHMPC_PROBLEM STREQUAL "pendulum" AND NHMPC_NX EQUAL 4 AND NHMPC_NU EQUAL 1)
        add_subdirectory(examples/firmware)
        add_test(NAME firmware_pendulum COMMAND firmware_pendulum)
    else()
        message(STATUS "examples/firmware skipped: it drives the cart-pole, this controller's problem is '${NHMPC_PROBLEM}'")
    endif()
endif()
