/* Board support: CMSDK APB timer 0 of the MPS2 (see board.h); a stub on the host. */
#include "board.h"

#if defined(__arm__) && defined(__ARM_ARCH_7EM__)

#define TIMER0 ((volatile uint32_t *)0x40000000u) /* CTRL, VALUE, RELOAD, INTSTATUS */

void board_init(void)
{
    TIMER0[0] = 0;
    TIMER0[2] = 0xFFFFFFFFu;
    TIMER0[1] = 0xFFFFFFFFu;
    TIMER0[0] = 1; /* enable, no interrupt */
}

uint32_t board_ticks(void) { return TIMER0[1]; }

int board_is_target(void) { return 1; }

double board_seconds(void)
{
    static uint32_t last = 0xFFFFFFFFu; /* the timer starts there */
    static uint64_t elapsed_ticks;
    uint32_t now = board_ticks();
    elapsed_ticks += (uint32_t)(last - now);
    last = now;
    return (double)elapsed_ticks * (BOARD_NS_PER_TICK * 1e-9);
}
#else
void board_init(void) {}
uint32_t board_ticks(void) { return 0; }
int board_is_target(void) { return 0; }
double board_seconds(void) { return 0.0; }
#endif

uint32_t board_instructions(uint32_t start, uint32_t stop) { return (uint32_t)(start - stop) * BOARD_NS_PER_TICK; }
