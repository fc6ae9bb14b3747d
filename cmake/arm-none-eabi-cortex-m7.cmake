# CMake toolchain file: bare-metal Cortex-M7 with the double-precision FPU (FPv5-D16), Debian's
# gcc-arm-none-eabi and newlib (libnewlib-arm-none-eabi); scripts/setup-cortex-m7.sh installs them.
#
#   cmake -S baremetal -B BUILD -DCMAKE_TOOLCHAIN_FILE=cmake/arm-none-eabi-cortex-m7.cmake ...
#
# The board (MPS2 AN500: memory map, start-up, semihosting) is the firmware project's business
# (baremetal/CMakeLists.txt); this file only chooses the compiler and the core.
set(CMAKE_SYSTEM_NAME Generic)
set(CMAKE_SYSTEM_PROCESSOR arm)
set(NHMPC_TARGET_TRIPLE arm-none-eabi)

find_program(NHMPC_CROSS_CC ${NHMPC_TARGET_TRIPLE}-gcc)
if(NOT NHMPC_CROSS_CC)
    message(FATAL_ERROR "${NHMPC_TARGET_TRIPLE}-gcc not found: run scripts/setup-cortex-m7.sh")
endif()
set(CMAKE_C_COMPILER "${NHMPC_CROSS_CC}")
set(CMAKE_AR "${NHMPC_TARGET_TRIPLE}-ar" CACHE FILEPATH "archiver")
set(CMAKE_RANLIB "${NHMPC_TARGET_TRIPLE}-ranlib" CACHE FILEPATH "ranlib")
# no operating system to link a test program against: CMake's compiler checks make a library
set(CMAKE_TRY_COMPILE_TARGET_TYPE STATIC_LIBRARY)

# the core and its ABI: hardware double precision in the FP registers; sections per function so
# that the firmware image keeps only what it calls
set(CMAKE_C_FLAGS_INIT "-mcpu=cortex-m7 -mfpu=fpv5-d16 -mfloat-abi=hard -mthumb -ffunction-sections -fdata-sections")
set(CMAKE_EXE_LINKER_FLAGS_INIT "-mcpu=cortex-m7 -mfpu=fpv5-d16 -mfloat-abi=hard -mthumb")

set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE ONLY)
