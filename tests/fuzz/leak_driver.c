/* Leak driver for valgrind memcheck (tests/fuzz/run_valgrind.sh).
 *
 *     leak_driver [SOLVES [CYCLES]]        (defaults 1000 and 100)
 *
 * Phase 1: SOLVES solves in closed loop on the generated RK4 model step (nhmpc_step,
 * as main_nhmpc.c does), from the hanging state [0, pi, 0, 0]; every 250 steps, or when
 * the plant leaves the state box, the loop restarts from the hanging state with
 * nhmpc_reset. Along the way it exercises the other paths that allocate or free:
 * get_trajectory, set_option (warm_start 0/1 alternating every 50 steps), a non-finite
 * x0 and an out-of-box x0 (the safe-input path), a NULL info.
 * Phase 2: CYCLES init/free cycles, each with options, one solve (so that IPOPT builds
 * its algorithm and MUMPS its factorisation before the free), get_trajectory, and a
 * second handle alive at the same time; nhmpc_free(NULL) at the end.
 * Exit 0 when every call returned a documented status and every u0_out was finite and
 * inside the input box; prints a summary of the statuses. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nhmpc.h"
#include "nhmpc_functions.h"

#define PI 3.14159265358979323846

static int bad = 0;
static long counts[32];
static double u_lb[NHMPC_NU], u_ub[NHMPC_NU];

static int checked_solve(nhmpc_solver *s, const double *x, double *u, nhmpc_info *info)
{
    int st = nhmpc_solve(s, x, u, info), i;
    if (st < 0 || st >= 32 || strcmp(nhmpc_status_name(st), "unknown") == 0) {
        fprintf(stderr, "leak_driver: undocumented status %d\n", st);
        ++bad;
        return st;
    }
    counts[st]++;
    for (i = 0; i < NHMPC_NU; ++i) {
        if (!isfinite(u[i]) || u[i] < u_lb[i] || u[i] > u_ub[i]) {
            fprintf(stderr, "leak_driver: u0_out[%d] = %g outside [%g, %g]\n", i, u[i], u_lb[i], u_ub[i]);
            ++bad;
        }
    }
    return st;
}

static void hanging(double *x)
{
    int i;
    for (i = 0; i < NHMPC_NX; ++i) x[i] = 0.0;
    if (NHMPC_NX > 1) x[1] = PI;
}

int main(int argc, char **argv)
{
    long solves = argc > 1 ? atol(argv[1]) : 1000, cycles = argc > 2 ? atol(argv[2]) : 100, t, c;
    const double *arg[NHMPC_STEP_SZ_ARG];
    double *res[NHMPC_STEP_SZ_RES];
    int iw[NHMPC_STEP_SZ_IW > 0 ? NHMPC_STEP_SZ_IW : 1];
    double work[NHMPC_STEP_SZ_W > 0 ? NHMPC_STEP_SZ_W : 1];
    double x[NHMPC_NX], x_next[NHMPC_NX], u[NHMPC_NU], xs[NHMPC_N_STATES * NHMPC_NX], us[NHMPC_M * NHMPC_NU];
    nhmpc_solver *s = NULL, *s2 = NULL;
    nhmpc_info info;
    int i, st, since_restart = 0;

    if (nhmpc_get_input_bounds(u_lb, u_ub) != NHMPC_OK) return 2;
    /* ---- phase 1: closed loop ---- */
    if (nhmpc_init(&s) != NHMPC_OK) {
        fprintf(stderr, "leak_driver: nhmpc_init failed\n");
        return 2;
    }
    hanging(x);
    for (t = 0; t < solves; ++t) {
        if (t % 50 == 0 && nhmpc_set_option(s, "warm_start", (double)((t / 50) % 2)) != NHMPC_OK) ++bad;
        if (t % 97 == 13) { /* a failed solve: non-finite x0, then one outside the box */
            double x_bad[NHMPC_NX];
            memcpy(x_bad, x, sizeof x_bad);
            x_bad[0] = (t % 2) ? NAN : 1e6;
            checked_solve(s, x_bad, u, &info);
            continue;
        }
        st = checked_solve(s, x, u, (t % 7 == 3) ? NULL : &info);
        if (t % 10 == 0) {
            int tr = nhmpc_get_trajectory(s, xs, us);
            if (tr != NHMPC_OK && tr != NHMPC_NO_SOLUTION) ++bad;
        }
        (void)st;
        arg[0] = x;
        arg[1] = u;
        res[0] = x_next;
        if (nhmpc_step(arg, res, iw, work, 0) != 0) {
            fprintf(stderr, "leak_driver: plant step failed\n");
            ++bad;
            break;
        }
        memcpy(x, x_next, sizeof x);
        ++since_restart;
        if (since_restart >= 250 || !nhmpc_all_finite(x, NHMPC_NX) || fabs(x[0]) > 2.0) {
            hanging(x);
            nhmpc_reset(s);
            since_restart = 0;
        }
    }
    nhmpc_free(s);
    s = NULL;

    /* ---- phase 2: init/free cycles ---- */
    for (c = 0; c < cycles; ++c) {
        if (nhmpc_init(&s) != NHMPC_OK) {
            fprintf(stderr, "leak_driver: nhmpc_init failed in cycle %ld\n", c);
            return 2;
        }
        if (nhmpc_set_option(s, "max_iter", 200) != NHMPC_OK || nhmpc_set_option(s, "tol", 1e-7) != NHMPC_OK
            || nhmpc_set_option(s, "warm_start", (double)(c % 2)) != NHMPC_OK
            || nhmpc_set_option(s, "no_such_option", 1.0) != NHMPC_INVALID_OPTION)
            ++bad;
        hanging(x);
        x[0] = 0.01 * (double)(c % 10);
        checked_solve(s, x, u, &info);
        if (c % 2 == 0) checked_solve(s, x, u, &info); /* a warm re-solve */
        nhmpc_get_trajectory(s, xs, us);
        if (c % 5 == 0) { /* two handles alive at once */
            if (nhmpc_init(&s2) != NHMPC_OK) return 2;
            checked_solve(s2, x, u, NULL);
            nhmpc_free(s2);
            s2 = NULL;
        }
        nhmpc_free(s);
        s = NULL;
    }
    nhmpc_free(NULL);

    printf("solves %ld\ncycles %ld\n", solves, cycles);
    for (i = 0; i < 32; ++i)
        if (counts[i]) printf("status %s %ld\n", nhmpc_status_name(i), counts[i]);
    printf("violations %d\n", bad);
    return bad != 0;
}
