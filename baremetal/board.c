/* Board support: CMSDK APB timer 0 of the MPS2 (see board.h); a stub on the host. */
#define _POSIX_C_SOURCE 199309L
#include "board.h"

#if defined(__arm__) && defined(__ARM_ARCH_7EM__)
#include <time.h>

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

/* newlib has no clock_gettime on bare metal: the controller's timing (nhmpc_wall_time, built
 * with _POSIX_TIMERS and _POSIX_MONOTONIC_CLOCK defined) reads the virtual clock, so the
 * solve times it reports are instruction counts in ns, deterministic like the counter. */
int clock_gettime(clockid_t clock_id, struct timespec *tp)
{
    static uint32_t last = 0xFFFFFFFFu; /* the timer starts there */
    static uint64_t elapsed_ticks;
    uint32_t now = board_ticks();
    (void)clock_id;
    elapsed_ticks += (uint32_t)(last - now);
    last = now;
    tp->tv_sec = (time_t)(elapsed_ticks / 25000000u);
    tp->tv_nsec = (long)(elapsed_ticks % 25000000u) * (long)BOARD_NS_PER_TICK;
    return 0;
}
#else
void board_init(void) {}
uint32_t board_ticks(void) { return 0; }
int board_is_target(void) { return 0; }
#endif

uint32_t board_instructions(uint32_t start, uint32_t stop) { return (uint32_t)(start - stop) * BOARD_NS_PER_TICK; }
