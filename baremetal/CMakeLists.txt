# Bare-metal firmware image of a generated tree (made by nhcodegen; see nhcodegen/baremetal.py):
# start-up, the board's linker script, newlib with semihosting (rdimon), a main and the payload.
#   cmake -S baremetal -B B -DCMAKE_TOOLCHAIN_FILE=cmake/arm-none-eabi-cortex-m7.cmake \
#         -DNHMPC_TREE=TREE -DNHMPC_CONFIG_DIR=DIR [-DNHMPC_NAME=nhmpc] [-DNHMPC_PAYLOAD=controller|functions]
# Without a toolchain file the same main and payload build for the host (the native reference).
# Outputs: libNAME.a (the payload), libnhmpc_runtime.a (controller payload: the runtime's C files)
# and main_NAME (the firmware image on the target, a host program otherwise).
cmake_minimum_required(VERSION 3.13)
project(nhmpc_baremetal C)

set(NHMPC_TREE "" CACHE PATH "generated tree: the C sources of nhcodegen build")
set(NHMPC_CONFIG_DIR "" CACHE PATH "directory of fw_config.h (written by nhcodegen)")
set(NHMPC_NAME "nhmpc" CACHE STRING "controller name (prefix of its files and symbols)")
set(NHMPC_PAYLOAD "controller" CACHE STRING "controller (NAME_solve in a closed loop) or functions (the CasADi functions alone)")
set(NHMPC_C_FLAGS "-O3;-std=c99;-Wall;-Wextra;-Werror;-pedantic" CACHE STRING "compile flags of every source")
if(NOT EXISTS "${NHMPC_TREE}/${NHMPC_NAME}_functions.c" OR NOT EXISTS "${NHMPC_CONFIG_DIR}/fw_config.h")
    message(FATAL_ERROR "set NHMPC_TREE to a generated tree and NHMPC_CONFIG_DIR to the directory of its fw_config.h")
endif()
set(bare_metal OFF)
if(CMAKE_SYSTEM_NAME STREQUAL "Generic")
    set(bare_metal ON)
endif()

function(nhmpc_c_target target)
    set_target_properties(${target} PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
    target_compile_options(${target} PRIVATE ${NHMPC_C_FLAGS})
    target_include_directories(${target} PUBLIC "${NHMPC_TREE}" "${NHMPC_CONFIG_DIR}" "${CMAKE_CURRENT_LIST_DIR}")
    if(bare_metal)
        # newlib on bare metal has no clock_gettime: the runtime's clock hook reads the board's
        # virtual clock instead (board.h, forced into every file so the hook's function is declared)
        target_compile_definitions(${target} PRIVATE "NHMPC_WALL_CLOCK=board_seconds()")
        target_compile_options(${target} PRIVATE -include "${CMAKE_CURRENT_LIST_DIR}/board.h")
    endif()
endfunction()

if(NHMPC_PAYLOAD STREQUAL "controller")
    # the runtime's C files (a copy of c_runtime/ in the tree) in libnhmpc_runtime.a, the controller's in
    # libNAME.a: nhcodegen passes both lists (file names in the tree); the C++ IPOPT adapter and the
    # hosted main_NAME.c are in neither
    set(NHMPC_RUNTIME_SOURCES "" CACHE STRING "runtime C files of the tree")
    set(NHMPC_SOURCES "" CACHE STRING "controller C files of the tree")
    list(TRANSFORM NHMPC_RUNTIME_SOURCES PREPEND "${NHMPC_TREE}/")
    list(TRANSFORM NHMPC_SOURCES PREPEND "${NHMPC_TREE}/")
    add_library(nhmpc_runtime STATIC ${NHMPC_RUNTIME_SOURCES})
    nhmpc_c_target(nhmpc_runtime)
    add_library(${NHMPC_NAME} STATIC ${NHMPC_SOURCES})
    nhmpc_c_target(${NHMPC_NAME})
    if(bare_metal)
        # the handle in .bss, sized at generation: no heap, and the image's bss is the controller's RAM
        string(TOUPPER "${NHMPC_NAME}" name_upper)
        target_compile_definitions(${NHMPC_NAME} PRIVATE ${name_upper}_STATIC_WORKSPACE)
    endif()
    target_link_libraries(${NHMPC_NAME} PUBLIC nhmpc_runtime m)
    set(main_source closed_loop.c)
elseif(NHMPC_PAYLOAD STREQUAL "functions")
    add_library(${NHMPC_NAME} STATIC "${NHMPC_TREE}/${NHMPC_NAME}_functions.c")
    nhmpc_c_target(${NHMPC_NAME})
    target_link_libraries(${NHMPC_NAME} PUBLIC m)
    set(main_source functions_probe.c)
else()
    message(FATAL_ERROR "NHMPC_PAYLOAD must be controller or functions, not '${NHMPC_PAYLOAD}'")
endif()

set(image_sources ${main_source} plant.c board.c)
if(bare_metal)
    list(APPEND image_sources startup.c)
endif()
add_executable(main_${NHMPC_NAME} ${image_sources})
nhmpc_c_target(main_${NHMPC_NAME})
target_link_libraries(main_${NHMPC_NAME} PRIVATE ${NHMPC_NAME})
if(bare_metal)
    # the board's memory map, newlib with semihosting (rdimon) for stdout and exit, unused code dropped
    target_link_options(main_${NHMPC_NAME} PRIVATE "-T${CMAKE_CURRENT_LIST_DIR}/mps2_an500.ld" --specs=rdimon.specs
        -Wl,--gc-sections "-Wl,-Map=${CMAKE_CURRENT_BINARY_DIR}/main_${NHMPC_NAME}.map")
endif()
