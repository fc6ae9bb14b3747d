# CMake toolchain file: 64-bit ARM Linux with Debian's cross compiler and an arm64 sysroot.
#
#   cmake -S SRC -B BUILD -DCMAKE_TOOLCHAIN_FILE=cmake/aarch64-linux-gnu.cmake [-DNHMPC_SYSROOT=DIR]
#
# The sysroot (IPOPT 3.11 and its run-time libraries, unpacked from Debian's arm64 .deb
# files by scripts/setup-aarch64.sh) is taken from, in order: -DNHMPC_SYSROOT=DIR, the
# environment variable NHMPC_SYSROOT, ${XDG_CACHE_HOME:-~/.cache}/nhcodegen/sysroot-aarch64.
# Headers and libraries are looked up inside it only; programs (the build tools) on the host.
set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR aarch64)
set(NHMPC_TARGET_TRIPLE aarch64-linux-gnu)

if(NOT NHMPC_SYSROOT)
    if(DEFINED ENV{NHMPC_SYSROOT} AND NOT "$ENV{NHMPC_SYSROOT}" STREQUAL "")
        set(NHMPC_SYSROOT "$ENV{NHMPC_SYSROOT}")
    elseif(DEFINED ENV{XDG_CACHE_HOME} AND NOT "$ENV{XDG_CACHE_HOME}" STREQUAL "")
        set(NHMPC_SYSROOT "$ENV{XDG_CACHE_HOME}/nhcodegen/sysroot-aarch64")
    else()
        set(NHMPC_SYSROOT "$ENV{HOME}/.cache/nhcodegen/sysroot-aarch64")
    endif()
endif()
set(NHMPC_SYSROOT "${NHMPC_SYSROOT}" CACHE PATH "arm64 sysroot made by scripts/setup-aarch64.sh")
# try_compile projects read this file again: hand them the same sysroot
list(APPEND CMAKE_TRY_COMPILE_PLATFORM_VARIABLES NHMPC_SYSROOT)
if(NOT EXISTS "${NHMPC_SYSROOT}/usr/include/coin/IpStdCInterface.h")
    message(FATAL_ERROR "no arm64 IPOPT in the sysroot '${NHMPC_SYSROOT}': run scripts/setup-aarch64.sh")
endif()

find_program(NHMPC_CROSS_CC ${NHMPC_TARGET_TRIPLE}-gcc)
find_program(NHMPC_CROSS_CXX ${NHMPC_TARGET_TRIPLE}-g++)
if(NOT NHMPC_CROSS_CC OR NOT NHMPC_CROSS_CXX)
    message(FATAL_ERROR "${NHMPC_TARGET_TRIPLE}-gcc / -g++ not found: run scripts/setup-aarch64.sh")
endif()
set(CMAKE_C_COMPILER "${NHMPC_CROSS_CC}")
set(CMAKE_CXX_COMPILER "${NHMPC_CROSS_CXX}")  # C++ headers and libstdc++.so come with the cross g++
set(CMAKE_AR "${NHMPC_TARGET_TRIPLE}-ar" CACHE FILEPATH "archiver")
set(CMAKE_RANLIB "${NHMPC_TARGET_TRIPLE}-ranlib" CACHE FILEPATH "ranlib")

set(CMAKE_SYSROOT "${NHMPC_SYSROOT}")
# pkg-config reads the target's .pc files (IPOPT's in /usr/lib/pkgconfig) and prefixes their paths
set(ENV{PKG_CONFIG_SYSROOT_DIR} "${NHMPC_SYSROOT}")
set(ENV{PKG_CONFIG_LIBDIR} "${NHMPC_SYSROOT}/usr/lib/pkgconfig:${NHMPC_SYSROOT}/usr/lib/${NHMPC_TARGET_TRIPLE}/pkgconfig:${NHMPC_SYSROOT}/usr/share/pkgconfig")
set(ENV{PKG_CONFIG_PATH} "")
set(CMAKE_FIND_ROOT_PATH "${NHMPC_SYSROOT}")
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_PACKAGE ONLY)

# libipopt.so sits in /usr/lib (Debian's IPOPT 3.11 is not multiarch); its own dependencies
# (MUMPS, BLAS, libstdc++, ...) must be found inside the sysroot when linking, not on the host
set(_nhmpc_libdirs "${NHMPC_SYSROOT}/usr/lib" "${NHMPC_SYSROOT}/usr/lib/${NHMPC_TARGET_TRIPLE}"
    "${NHMPC_SYSROOT}/lib/${NHMPC_TARGET_TRIPLE}")
string(REPLACE ";" ":" _nhmpc_rpath_link "${_nhmpc_libdirs}")
set(CMAKE_EXE_LINKER_FLAGS_INIT "-L${NHMPC_SYSROOT}/usr/lib -Wl,-rpath-link,${_nhmpc_rpath_link}")
set(CMAKE_SHARED_LINKER_FLAGS_INIT "-L${NHMPC_SYSROOT}/usr/lib -Wl,-rpath-link,${_nhmpc_rpath_link}")

# add_test() and try_run() run the arm64 programs under qemu with the same sysroot
find_program(NHMPC_QEMU NAMES qemu-aarch64 qemu-aarch64-static)
if(NHMPC_QEMU)
    set(CMAKE_CROSSCOMPILING_EMULATOR "${NHMPC_QEMU};-L;${NHMPC_SYSROOT}")
endif()
