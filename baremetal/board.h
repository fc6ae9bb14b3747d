/* Board support of the bare-metal firmware: a deterministic instruction counter.
 *
 * Under qemu-system-arm -icount shift=0 every guest instruction advances the virtual clock by
 * exactly 1 ns, and the MPS2's CMSDK APB timer 0 counts that clock at 25 MHz: one tick is 40
 * instructions. board_instructions() of two readings is therefore the instruction count
 * between them, in steps of 40 (the same in every run; no host timing enters). On the host
 * (the same firmware built natively, to compare J) the counter reads 0. */
#ifndef NHMPC_BOARD_H
#define NHMPC_BOARD_H

#include <stdint.h>

#define BOARD_NS_PER_TICK 40u /* 1e9 / 25 MHz */

void board_init(void);
uint32_t board_ticks(void);
/* instructions between two board_ticks() readings (the timer counts down; wraps after 171 s) */
uint32_t board_instructions(uint32_t start, uint32_t stop);
/* 1 on the emulated board, 0 on the host */
int board_is_target(void);
/* seconds of the virtual clock (instructions * 1 ns) since board_init: the controller's clock
 * (NHMPC_WALL_CLOCK), so info.solve_time on the target is a deterministic figure too */
double board_seconds(void);

#endif
