/* Memory map of the Arm MPS2 board with the AN500 FPGA image (Cortex-M7), as qemu-system-arm
 * -M mps2-an500 models it: 4 MB ZBT SSRAM1 at 0 (code; the vector table at its start, where
 * the core reads its initial SP and reset vector) and 16 MB PSRAM at 0x60000000 (data, heap and
 * stack). Both are RAM that the loader fills from the ELF file: .data needs no copy.
 * Not the 4 MB SSRAM2/3 at 0x20000000: qemu's semihosting SYS_HEAPINFO, which newlib's start-up
 * and sbrk obey, reports the heap limit and the stack at the top of the PSRAM (0x61000000), and
 * a heap grown past the SSRAM's 4 MB would wrap into its mirror at 0x20400000 without a fault.
 * Symbols for newlib's rdimon start-up: __bss_start__/__bss_end__ (zeroed), end/__end__
 * (heap start), __stack (initial stack when semihosting reports none). */
MEMORY
{
    CODE (rx)  : ORIGIN = 0x00000000, LENGTH = 4M
    RAM  (rwx) : ORIGIN = 0x60000000, LENGTH = 16M
}
ENTRY(Reset_Handler)
STACK_SIZE = 256K;

SECTIONS
{
    .text :
    {
        KEEP(*(.vectors))
        *(.text*)
        KEEP(*(.init))
        KEEP(*(.fini))
        *(.rodata*)
        . = ALIGN(4);
        __preinit_array_start = .;
        KEEP(*(.preinit_array))
        __preinit_array_end = .;
        __init_array_start = .;
        KEEP(*(SORT(.init_array.*)))
        KEEP(*(.init_array))
        __init_array_end = .;
        __fini_array_start = .;
        KEEP(*(SORT(.fini_array.*)))
        KEEP(*(.fini_array))
        __fini_array_end = .;
    } > CODE
    .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > CODE
    .data : { *(.data*) . = ALIGN(8); } > RAM
    .bss (NOLOAD) :
    {
        __bss_start__ = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(8);
        __bss_end__ = .;
    } > RAM
    end = .;
    __end__ = .;
    __stack = ORIGIN(RAM) + LENGTH(RAM);
    __heap_limit = __stack - STACK_SIZE;
    ASSERT(end <= __heap_limit, "data and bss do not fit in RAM below the stack")
}
