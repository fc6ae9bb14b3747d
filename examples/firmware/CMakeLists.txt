# Firmware example: links a generated controller's libnhmpc.a, the shared runtime libnhmpc_runtime.a,
# IPOPT, the C++ runtime IPOPT itself needs (the runtime's IPOPT adapter is C++ behind a C API) and libm;
# nothing else.
#   cmake -S examples/firmware -B build/fw -DNHMPC_BUILD_DIR=/path/to/build && cmake --build build/fw
cmake_minimum_required(VERSION 3.13)
project(nhmpc_firmware_example C)
if(NOT TARGET nhmpc)
    set(NHMPC_BUILD_DIR "" CACHE PATH "directory made by nhcodegen build")
    if(NOT EXISTS "${NHMPC_BUILD_DIR}/libnhmpc.a")
        message(FATAL_ERROR "set NHMPC_BUILD_DIR to a directory made by nhcodegen build (no libnhmpc.a in '${NHMPC_BUILD_DIR}')")
    endif()
    # IPOPT's include directory from its pkg-config file; -lipopt alone links it
    find_package(PkgConfig REQUIRED)
    pkg_check_modules(IPOPT REQUIRED ipopt)
    add_library(nhmpc STATIC IMPORTED)
    set_target_properties(nhmpc PROPERTIES IMPORTED_LOCATION "${NHMPC_BUILD_DIR}/libnhmpc.a"
        INTERFACE_INCLUDE_DIRECTORIES "${NHMPC_BUILD_DIR};${IPOPT_INCLUDE_DIRS}"
        INTERFACE_LINK_LIBRARIES "${NHMPC_BUILD_DIR}/libnhmpc_runtime.a;ipopt;stdc++;m")
endif()
add_executable(firmware_pendulum firmware_pendulum.c)
set_target_properties(firmware_pendulum PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_options(firmware_pendulum PRIVATE -O2 -Wall -Wextra -Werror -pedantic)
target_link_libraries(firmware_pendulum PRIVATE nhmpc)
