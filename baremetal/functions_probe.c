/* Bare-metal probe of a build's CasADi-generated functions (NAME_functions.c): the toolchain,
 * start-up, semihosting and instruction counting on code the project generates, without a
 * solver. It rolls the model out with NAME_step from x_init under a fixed input sequence
 * inside the input box, and at every step evaluates every generated function on inputs from a
 * fixed pseudo-random sequence (the same on every machine).
 *
 * Output: "f,t,name,weighted_sum,abs_sum" per function and step, "eval,t,instructions" (all
 * functions of step t), then "# key value" lines; numbers with 17 digits, so that the host
 * and the target can be compared to rounding. */
#include <stdio.h>

#include "board.h"
#include "fw_config.h"
#include "plant.h"

typedef int (*fw_eval)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);
typedef struct {
    const char *name;
    fw_eval eval;
    casadi_int (*n_in)(void);
    casadi_int (*n_out)(void);
    const casadi_int *(*sparsity_in)(casadi_int);
    const casadi_int *(*sparsity_out)(casadi_int);
    int (*work)(casadi_int *, casadi_int *, casadi_int *, casadi_int *);
} fw_function;

#define FW_ENTRY(f) {#f, f, f##_n_in, f##_n_out, f##_sparsity_in, f##_sparsity_out, f##_work},
static const fw_function functions[] = {FW_FUNCTIONS(FW_ENTRY)};
#define N_FUNCTIONS ((int)(sizeof functions / sizeof functions[0]))

#define ARENA_DOUBLES (1 << 17)
#define ARENA_INTS (1 << 14)
#define MAX_ARGS 64
static double arena[ARENA_DOUBLES];
static casadi_int iarena[ARENA_INTS];

/* CasADi's compressed sparsity: nrow, ncol, then 1 (dense) or colind[ncol + 1] and rows */
static long nnz(const casadi_int *sp)
{
    return sp[2] == 1 && sp[1] > 0 ? (long)sp[0] * sp[1] : (long)sp[2 + sp[1]];
}

static unsigned long lcg_state = 12345u;
static double next_uniform(void) /* in [-1, 1), 31-bit LCG: integer arithmetic, exact everywhere */
{
    lcg_state = (1103515245u * lcg_state + 12345u) & 0x7FFFFFFFu;
    return (double)lcg_state / 1073741824.0 - 1.0;
}

/* evaluate function k on fresh inputs; returns 0 or an error code */
static int probe(int k, int t)
{
    const fw_function *f = &functions[k];
    const casadi_real *arg[MAX_ARGS];
    casadi_real *res[MAX_ARGS];
    casadi_int sz_arg, sz_res, sz_iw, sz_w, i, j;
    long used = 0, out_start, out_end;
    double weighted = 0.0, absolute = 0.0;
    if (f->work(&sz_arg, &sz_res, &sz_iw, &sz_w) != 0 || sz_arg > MAX_ARGS || sz_res > MAX_ARGS || sz_iw > ARENA_INTS)
        return 3;
    for (i = 0; i < sz_arg; ++i) arg[i] = 0;
    for (i = 0; i < sz_res; ++i) res[i] = 0;
    for (i = 0; i < f->n_in(); ++i) {
        long n = nnz(f->sparsity_in(i));
        if (used + n > ARENA_DOUBLES) return 4;
        for (j = 0; j < n; ++j) arena[used + j] = next_uniform();
        arg[i] = arena + used;
        used += n;
    }
    out_start = used;
    for (i = 0; i < f->n_out(); ++i) {
        long n = nnz(f->sparsity_out(i));
        res[i] = arena + used;
        used += n;
    }
    out_end = used;
    if (used + sz_w > ARENA_DOUBLES) return 4;
    if (f->eval(arg, res, iarena, arena + used, 0) != 0) return 5;
    for (j = out_start; j < out_end; ++j) {
        weighted += arena[j] * (double)(1 + (j - out_start) % 7);
        absolute += arena[j] < 0 ? -arena[j] : arena[j];
    }
    printf("f,%d,%s,%.17g,%.17g\n", t, f->name, weighted, absolute);
    return 0;
}

int main(void)
{
    static const double x_init[FW_NX] = FW_X_INIT, u_lb[FW_NU] = FW_U_LB, u_ub[FW_NU] = FW_U_UB, u_ref[FW_NU] = FW_U_REF;
    double x[FW_NX], x_next[FW_NX], u[FW_NU];
    uint32_t t0, used, total = 0, worst = 0;
    int t, i, k, status;

    board_init();
    if (!plant_fits()) {
        printf("# error the plant step %s_step needs more work memory than this firmware has\n", FW_NAME);
        return 2;
    }
    printf("# target %s\n# functions %d\n", board_is_target() ? FW_TARGET : "host", N_FUNCTIONS);
    for (i = 0; i < FW_NX; ++i) x[i] = x_init[i];
    for (t = 0; t < FW_PROBE_STEPS; ++t) {
        t0 = board_ticks();
        for (k = 0; k < N_FUNCTIONS; ++k) {
            status = probe(k, t);
            if (status != 0) {
                printf("# error %s failed (%d)\n", functions[k].name, status);
                return 2;
            }
        }
        used = board_instructions(t0, board_ticks());
        total += used;
        if (used > worst) worst = used;
        printf("eval,%d,%lu\n", t, (unsigned long)used);
        /* a periodic input pattern inside the box: reference plus a quarter of the box half-width */
        for (i = 0; i < FW_NU; ++i) {
            double half = 0.5 * (u_ub[i] - u_lb[i]), phase = (double)((t + 3 * i) % 8) / 4.0 - 1.0;
            u[i] = u_ref[i] + 0.25 * (half < 1e6 ? half : 1.0) * phase;
        }
        if (plant_step(x, u, x_next) != 0) {
            printf("# error plant step failed\n");
            return 2;
        }
        for (i = 0; i < FW_NX; ++i) x[i] = x_next[i];
    }
    printf("# steps_taken %d\n# total_eval_instructions %lu\n# max_eval_instructions %lu\n# final_state", FW_PROBE_STEPS,
           (unsigned long)total, (unsigned long)worst);
    for (i = 0; i < FW_NX; ++i) printf(" %.17g", x[i]);
    printf("\n");
    return 0;
}
