/* Start-up of the bare-metal firmware on a Cortex-M7 (MPS2 AN500): vector table, reset handler,
 * fault handlers. The reset handler turns the floating-point unit on (CPACR: the code is built
 * with -mfloat-abi=hard, and the first FP instruction would fault with it off) and hands over
 * to newlib's rdimon start-up (_mainCRTStartup: stack, .bss, semihosting handles, argv, main,
 * exit). A fault prints its registers through semihosting and ends qemu with a non-zero status,
 * so that a crash is an error message, never a hang. */
#include <stdint.h>

extern uint32_t __stack;
extern void _mainCRTStartup(void);
void Reset_Handler(void);
void Fault_Handler(void);

#define SCB_CPACR (*(volatile uint32_t *)0xE000ED88u)
#define SCB_CFSR (*(volatile uint32_t *)0xE000ED28u)
#define SCB_HFSR (*(volatile uint32_t *)0xE000ED2Cu)
#define SEMIHOSTING_SYS_WRITE0 0x04
#define SEMIHOSTING_SYS_EXIT 0x18
#define ADP_STOPPED_RUN_TIME_ERROR 0x20023

static void semihosting(uint32_t op, const void *arg)
{
    register uint32_t r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
}

static void put_hex(char *out, uint32_t v)
{
    int i;
    for (i = 7; i >= 0; --i, v >>= 4) out[i] = "0123456789abcdef"[v & 0xFu];
}

void Fault_Handler(void)
{
    char msg[] = "firmware: fault, CFSR 0x........ HFSR 0x........\n";
    put_hex(msg + 24, SCB_CFSR);
    put_hex(msg + 40, SCB_HFSR);
    semihosting(SEMIHOSTING_SYS_WRITE0, msg);
    semihosting(SEMIHOSTING_SYS_EXIT, (const void *)ADP_STOPPED_RUN_TIME_ERROR);
    for (;;) {
    }
}

void Reset_Handler(void)
{
    SCB_CPACR |= 0xFu << 20; /* CP10 and CP11: full access */
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    _mainCRTStartup();
    Fault_Handler(); /* not reached: _mainCRTStartup ends in exit() */
}

/* initial SP, reset, NMI, HardFault, MemManage, BusFault, UsageFault; no interrupts are used */
__attribute__((section(".vectors"), used)) static void (*const vectors[16])(void) = {
    (void (*)(void))(uintptr_t)&__stack, Reset_Handler, Fault_Handler, Fault_Handler,
    Fault_Handler, Fault_Handler, Fault_Handler,
};
