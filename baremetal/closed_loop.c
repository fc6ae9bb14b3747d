/* Bare-metal closed loop of a generated controller: the default swing-up (the problem's x_init,
 * steps, Q, R and references, from fw_config.h) with the plant simulated in double by the
 * generated RK4 step of the model (NAME_step, the plant of main_NAME as well), so that J is the
 * same number main_NAME prints natively. Around every NAME_solve the board's instruction
 * counter (board.h) is read.
 *
 * Output (semihosting stdout): "solve,t,status,iterations,instructions" per step, then
 * "# key value" summary lines. Built for the host as well (counts 0) to compare J. */
#include <stdio.h>

#include "board.h"
#include "fw_config.h"
#include "plant.h"

/* (v - ref)' W (v - ref), the stage cost of main_NAME */
static double quad(const double *W, const double *v, const double *ref, int n)
{
    double acc = 0.0;
    int i, j;
    for (i = 0; i < n; ++i)
        for (j = 0; j < n; ++j) acc += (v[i] - ref[i]) * W[i * n + j] * (v[j] - ref[j]);
    return acc;
}

int main(void)
{
    static const double x_init[FW_NX] = FW_X_INIT, Q[FW_NX * FW_NX] = FW_Q, R[FW_NU * FW_NU] = FW_R;
    static const double x_ref[FW_NX] = FW_X_REF, u_ref[FW_NU] = FW_U_REF;
    double x[FW_NX], x_next[FW_NX], u[FW_NU], cost = 0.0;
    FW_fn(solver) *s = NULL;
    FW_fn(info) info;
    uint32_t t0, used, total = 0, worst = 0;
    int t, i, status, failed_at = -1, taken;

    board_init();
    if (!plant_fits()) {
        printf("# error the plant step %s_step needs more work memory than this firmware has\n", FW_NAME);
        return 2;
    }
    t0 = board_ticks();
    status = FW_fn(init)(&s);
    used = board_instructions(t0, board_ticks());
    printf("# target %s\n# init_status %d\n# init_instructions %lu\n", board_is_target() ? FW_TARGET : "host", status,
           (unsigned long)used);
    if (status != 0) return 2;
    for (i = 0; i < FW_NX; ++i) x[i] = x_init[i];
    for (t = 0; t < FW_STEPS; ++t) {
        t0 = board_ticks();
        status = FW_fn(solve)(s, x, u, &info);
        used = board_instructions(t0, board_ticks());
        total += used;
        if (used > worst) worst = used;
        printf("solve,%d,%d,%d,%lu\n", t, status, info.iterations, (unsigned long)used);
        if (status != 0 && status != 1) { /* NHMPC_OK, NHMPC_OK_ACCEPTABLE */
            failed_at = t;
            break;
        }
        cost += quad(Q, x, x_ref, FW_NX) + quad(R, u, u_ref, FW_NU);
        if (plant_step(x, u, x_next) != 0) {
            printf("# error plant step failed\n");
            FW_fn(free)(s);
            return 2;
        }
        for (i = 0; i < FW_NX; ++i) x[i] = x_next[i];
    }
    taken = failed_at < 0 ? FW_STEPS : failed_at;
    printf("# steps_taken %d\n# feasible %d\n# cost %.17g\n# total_solve_instructions %lu\n# max_solve_instructions %lu\n",
           taken, failed_at < 0, cost, (unsigned long)total, (unsigned long)worst);
    printf("# final_state");
    for (i = 0; i < FW_NX; ++i) printf(" %.17g", x[i]);
    printf("\n");
    FW_fn(free)(s);
    return failed_at < 0 ? 0 : 1;
}
