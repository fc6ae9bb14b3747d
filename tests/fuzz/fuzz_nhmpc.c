/* libFuzzer harness of a generated nhmpc controller (the public API of nhmpc.h).
 *
 * The input bytes are decoded into a sequence of API calls on up to NSLOT handles:
 * init (a second init is a second handle), free (also nhmpc_free(NULL)), solve with x0
 * from the bytes (raw doubles: NaN, Inf, huge, denormals; special values around the
 * state box; near-real states around the hanging [0, pi, 0, 0] and upright [0, 0, 0, 0]
 * states), short closed loops on the generated model step, set_option with arbitrary
 * names and values, get_trajectory, reset, get_input_bounds, and NULL for every pointer.
 * No use after free: a freed slot is set to NULL and a NULL handle is what is passed.
 *
 * After every call the harness checks (and aborts on a violation, which libFuzzer
 * reports as a crash):
 *   - the return value is one of the documented nhmpc_status codes (and, per call,
 *     one that the call can document: e.g. set_option only OK/INVALID_OPTION/NULL_ARGUMENT);
 *   - after nhmpc_solve with non-NULL u0_out: u0_out is finite and inside
 *     nhmpc_get_input_bounds(); info (if not NULL) is written on every path, also
 *     u0_out = NULL, with info->status equal to the return value; a non-finite x0
 *     gives NHMPC_INVALID_X0, a NULL handle/x0 gives NHMPC_NULL_ARGUMENT; and the
 *     safe-input policy holds exactly: the harness models it (the plan from
 *     get_trajectory after each success, one stage further per consecutive failure, zero
 *     once used up or before any success, clipped) and compares u0_out bit for bit;
 *   - with the state box of the build (FUZZ_X_LB/FUZZ_X_UB, which run_fuzz.sh takes from
 *     manifest.json): finite x0 is rejected with NHMPC_X0_OUT_OF_BOUNDS exactly when it
 *     lies outside the box by more than NHMPC_X0_BOUND_TOL * max(1, |bound|) (closer, it
 *     is clipped to the box widened by NHMPC_X0_SOLVER_MARGIN and solved; the plan then
 *     starts inside that widened box);
 *   - nhmpc_set_option: a name of the build's option table (FUZZ_OPTIONS) with a value in
 *     its range is accepted, anything else refused with NHMPC_INVALID_OPTION, exactly;
 *   - nhmpc_get_trajectory: the trajectory is finite (exact-size heap buffers, so ASan
 *     sees any overflow);
 *   - "No call prints unless print_level > 0": stdout (fd 1) is redirected to a
 *     temporary file whose size must stay 0 while no handle has print_level > 0.
 *
 * Bounded executions: every handle gets max_iter = FUZZ_MAX_ITER and max_cpu_time =
 * FUZZ_MAX_CPU_TIME right after init, and a fuzzed set_option of either that is accepted
 * with a larger value is followed by setting the cap again; at most FUZZ_MAX_SOLVES solves
 * per input.
 *
 * Build (tests/fuzz/run_fuzz.sh does this):
 *   clang -g -O1 -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all \
 *     -I BUILD -I /usr/include/coin tests/fuzz/fuzz_nhmpc.c BUILD/nhmpc.c \
 *     BUILD/nhmpc_functions.c BUILD/nhmpc_runtime.c -lipopt -lm -o fuzz_nhmpc
 */
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "nhmpc.h"
#include "nhmpc_functions.h"

#ifndef FUZZ_MAX_ITER
#define FUZZ_MAX_ITER 50
#endif
/* With FUZZ_DETERMINISTIC (run_fuzz.sh sets it for seeded runs) no time limit decides an
 * outcome: executions are bounded by max_iter alone, and an accepted fuzzed time limit is
 * raised to FUZZ_MAX_CPU_TIME at once, so the same seed gives the same run on any load. */
#ifndef FUZZ_MAX_CPU_TIME
#ifdef FUZZ_DETERMINISTIC
#define FUZZ_MAX_CPU_TIME 1e3
#else
#define FUZZ_MAX_CPU_TIME 0.05
#endif
#endif
#ifndef FUZZ_MAX_SOLVES
#define FUZZ_MAX_SOLVES 16
#endif
#define NSLOT 3
#define MAX_OPS 64
#define PI 3.14159265358979323846

/* ---- failure reporting ---------------------------------------------------------- */
#define FUZZ_CHECK(cond, ...)                                                          \
    do {                                                                               \
        if (!(cond)) {                                                                 \
            fprintf(stderr, "fuzz_nhmpc: CHECK(%s) failed at %s:%d: ", #cond, __FILE__, \
                    __LINE__);                                                         \
            fprintf(stderr, __VA_ARGS__);                                              \
            fputc('\n', stderr);                                                       \
            abort();                                                                   \
        }                                                                              \
    } while (0)

static int documented_status(int st)
{
    return (st >= NHMPC_OK && st <= NHMPC_INTERNAL_ERROR) || (st >= NHMPC_INVALID_X0 && st <= NHMPC_OUT_OF_MEMORY);
}

/* ---- byte reader ---------------------------------------------------------------- */
typedef struct {
    const uint8_t *p;
    size_t n, pos;
} reader;

static uint8_t rd_u8(reader *r) { return r->pos < r->n ? r->p[r->pos++] : 0; }
static uint16_t rd_u16(reader *r)
{
    uint16_t a = rd_u8(r);
    return (uint16_t)(a | (uint16_t)rd_u8(r) << 8);
}
static double rd_raw_double(reader *r)
{
    uint8_t b[8] = {0};
    double d;
    size_t i;
    for (i = 0; i < 8; ++i) b[i] = rd_u8(r);
    memcpy(&d, b, sizeof d);
    return d;
}

/* interesting doubles: IEEE specials, the pendulum's state and input box edges and the
 * x0 acceptance tolerance around them, magnitudes that overflow in the model */
static double special_value(uint8_t k)
{
    const double tol = NHMPC_X0_BOUND_TOL;
    static const double box[] = {2.0, 18.84955592153876, 10.0, 80.0, PI, 2.0 * PI};
    switch (k % 24) {
    case 0: return 0.0;
    case 1: return -0.0;
    case 2: return NAN;
    case 3: return -NAN;
    case 4: return INFINITY;
    case 5: return -INFINITY;
    case 6: return DBL_MAX;
    case 7: return -DBL_MAX;
    case 8: return DBL_MIN;
    case 9: return 4.9406564584124654e-324; /* smallest denormal */
    case 10: return -2.2250738585072009e-308; /* largest denormal, negative */
    case 11: return 1e300;
    case 12: return -1e300;
    case 13: return 1e20;
    case 14: return 1e-300;
    default: {
        double b = box[(k / 24u) % (sizeof box / sizeof box[0])], t = tol * (b > 1.0 ? b : 1.0);
        switch (k % 24) {
        case 15: return b;
        case 16: return -b;
        case 17: return b + 0.5 * t;   /* inside the accepted tolerance */
        case 18: return -b - 0.5 * t;
        case 19: return nextafter(b + t, 0.0);
        case 20: return nextafter(b + t, INFINITY);   /* just outside */
        case 21: return -nextafter(b + t, INFINITY);
        case 22: return nextafter(b, INFINITY);
        default: return b * 1.5;
        }
    }
    }
}

static const double perturb_scale[8] = {0.0, 1e-9, 1e-6, 1e-3, 0.05, 0.3, 1.0, 5.0};

/* x0 from the bytes, in one of several modes */
static void rd_state(reader *r, double *x)
{
    uint8_t mode = rd_u8(r);
    int i;
    switch (mode % 6) {
    case 0: /* raw bit patterns */
        for (i = 0; i < NHMPC_NX; ++i) x[i] = rd_raw_double(r);
        break;
    case 1: /* specials per component */
        for (i = 0; i < NHMPC_NX; ++i) x[i] = special_value(rd_u8(r));
        break;
    case 2: /* near the hanging state [0, pi, 0, 0] (the swing-up start) */
    case 3: { /* near the upright state [0, 0, 0, 0] */
        double scale = perturb_scale[rd_u8(r) % 8];
        for (i = 0; i < NHMPC_NX; ++i) {
            double base = (mode % 6 == 2 && i == 1) ? PI : 0.0;
            x[i] = base + scale * ((double)(int16_t)rd_u16(r) / 32768.0);
        }
        break;
    }
    case 4: /* near-real state with one component replaced by a special value */
    {
        uint8_t which = rd_u8(r);
        double scale = perturb_scale[rd_u8(r) % 8];
        for (i = 0; i < NHMPC_NX; ++i) x[i] = (i == 1 ? PI : 0.0) + scale * ((double)(int16_t)rd_u16(r) / 32768.0);
        x[which % NHMPC_NX] = special_value(rd_u8(r));
        break;
    }
    default: /* uniformly over a box slightly larger than the state box */
        for (i = 0; i < NHMPC_NX; ++i) {
            static const double half[4] = {2.2, 20.0, 11.0, 11.0};
            x[i] = half[i % 4] * ((double)(int16_t)rd_u16(r) / 32768.0);
        }
        break;
    }
}

/* ---- option names and values ---------------------------------------------------- */
/* The options of the build (FUZZ_OPTIONS: run_fuzz.sh renders it from the manifest, which
 * carries the table that the C dispatch is rendered from): name, accepted range, integrality. */
typedef struct {
    const char *name;
    double low, high;
    int low_open, integer;
} fuzz_option;
#ifndef FUZZ_OPTIONS
#error "FUZZ_OPTIONS (the build's option table) is generated by run_fuzz.sh from manifest.json"
#endif
static const fuzz_option options[] = FUZZ_OPTIONS;
#ifndef FUZZ_U_REF
#error "FUZZ_U_REF (the build's equilibrium input) is generated by run_fuzz.sh from manifest.json"
#endif
static const double fuzz_u_ref[NHMPC_NU] = FUZZ_U_REF; /* the safe input once no plan is left */
#define N_VALID (sizeof options / sizeof options[0])
static const char *const invalid_names[] = {
    "", "MAX_ITER", "max_iter ", " tol", "max_ite", "max_iterx", "linear_solver", "warm_start_init_point",
    "hessian_approximation", "sb", "print_level\t", "acceptable_iter", "mu_strategy",
    "max_cpu_time_", "option_file_name", "print_user_options", "output_file", "max_wall_time\n", "bound_fra",
    "warm_start_mult_bound_push2", "slack_bound_push", "mu_target", "nlp_scaling_method",
    "a_very_long_option_name_that_is_longer_than_the_64_byte_key_buffer_used_by_the_controller_xxxxxxxxxxxxxxxxxx"};
#define N_INVALID (sizeof invalid_names / sizeof invalid_names[0])

static double rd_option_value(reader *r)
{
    uint8_t mode = rd_u8(r);
    switch (mode % 4) {
    case 0: return rd_raw_double(r);
    case 1: return special_value(rd_u8(r));
    case 2: return (double)(int16_t)rd_u16(r);        /* small integers, negatives */
    default: return pow(10.0, (double)((int8_t)rd_u8(r)) / 4.0); /* 1e-32 .. 1e32 */
    }
}

static const fuzz_option *find_option(const char *name)
{
    size_t i;
    for (i = 0; i < N_VALID; ++i)
        if (strcmp(name, options[i].name) == 0) return &options[i];
    return NULL;
}

/* 1 if the table says the controller accepts name = v, else 0: the oracle is exact */
static int option_expected(const char *name, double v)
{
    const fuzz_option *o = find_option(name);
    if (o == NULL || !isfinite(v) || v > o->high || v < o->low) return 0;
    if (o->low_open && v == o->low) return 0;
    return !o->integer || v == floor(v);
}

/* ---- harness state --------------------------------------------------------------- */
typedef struct {
    nhmpc_solver *h;
    int ever_ok;   /* a solve returned OK/OK_ACCEPTABLE since init or reset */
    long failures; /* failed solves since the last successful one (the model of the policy) */
    double plan[NHMPC_M * NHMPC_NU]; /* inputs of the last successful plan (get_trajectory) */
    int verbose;   /* print_level > 0 was accepted */
    double x[NHMPC_NX]; /* closed-loop plant state */
} slot;

static slot slots[NSLOT];
static double u_lb[NHMPC_NU], u_ub[NHMPC_NU];
static int stdout_fd_is_file = 0;
static int trace = 0; /* FUZZ_NHMPC_TRACE=1: one stderr line per solve */
static int solves_left = 0;

static void trace_solve(const char *what, const double *x0, int st, int iterations, const double *u)
{
    int i;
    fprintf(stderr, "%s x0 =", what);
    for (i = 0; x0 != NULL && i < NHMPC_NX; ++i) fprintf(stderr, " %.6g", x0[i]);
    fprintf(stderr, " -> %s (%d it) u =", nhmpc_status_name(st), iterations);
    for (i = 0; u != NULL && i < NHMPC_NU; ++i) fprintf(stderr, " %.6g", u[i]);
    fputc('\n', stderr);
}

static void truncate_stdout(void)
{
    fflush(stdout);
    if (ftruncate(1, 0) == 0) lseek(1, 0, SEEK_SET);
}

static void check_quiet(const char *after)
{
    static int was_loud = 0;
    struct stat st;
    int i;
    if (!stdout_fd_is_file) return;
    for (i = 0; i < NSLOT; ++i) {
        if (slots[i].verbose) {
            was_loud = 1;
            return;
        }
    }
    if (was_loud) { /* every handle is quiet again: what the loud ones printed is allowed */
        truncate_stdout();
        was_loud = 0;
        return;
    }
    fflush(stdout);
    if (fstat(1, &st) == 0) FUZZ_CHECK(st.st_size == 0, "%lld bytes on stdout after %s with print_level 0", (long long)st.st_size, after);
}

static void check_status(int st, const char *call)
{
    FUZZ_CHECK(documented_status(st), "%s returned undocumented status %d", call, st);
}

static void apply_caps(nhmpc_solver *h)
{
    int st = nhmpc_set_option(h, "max_iter", FUZZ_MAX_ITER);
    FUZZ_CHECK(st == NHMPC_OK, "max_iter cap refused: %d", st);
    st = nhmpc_set_option(h, "max_cpu_time", FUZZ_MAX_CPU_TIME);
    FUZZ_CHECK(st == NHMPC_OK, "max_cpu_time cap refused: %d", st);
}

static void op_init(slot *sl)
{
    nhmpc_solver *h = (nhmpc_solver *)&h; /* a non-NULL garbage value: init must overwrite it */
    int st = nhmpc_init(&h);
    check_status(st, "nhmpc_init");
    FUZZ_CHECK(st == NHMPC_OK || st == NHMPC_OUT_OF_MEMORY || st == NHMPC_INTERNAL_ERROR, "nhmpc_init: %d", st);
    FUZZ_CHECK((st == NHMPC_OK) == (h != NULL), "nhmpc_init: status %d with handle %p", st, (void *)h);
    if (h == NULL) return;
    apply_caps(h);
    /* a second init on an occupied slot is a second handle: free the old one first
     * (the slot holds the only pointer to it) */
    if (sl->h != NULL) FUZZ_CHECK(nhmpc_free(sl->h) == NHMPC_OK, "nhmpc_free");
    sl->h = h;
    sl->ever_ok = 0;
    sl->failures = 0;
    sl->verbose = 0;
    memset(sl->x, 0, sizeof sl->x); /* the hanging state of the pendulum: theta = pi */
    if (NHMPC_NX > 1) sl->x[1] = PI;
}

/* One nhmpc_solve and every check of its result; the input is copied to u_copy (if
 * not NULL). sl is the handle's slot (NULL when the handle passed is NULL). */
static int solve_and_check(slot *sl, nhmpc_solver *h, const double *x0_in, int null_u, int null_info, double *u_copy)
{
    /* x0 and u0_out on the heap with their exact sizes: ASan reports any access past them */
    double *x0 = NULL, *u = (double *)malloc(sizeof(double) * NHMPC_NU), *u_out = null_u ? NULL : u;
    nhmpc_info info, *ip = null_info ? NULL : &info;
    int st, i, x0_finite = x0_in != NULL && nhmpc_all_finite(x0_in, NHMPC_NX);
    FUZZ_CHECK(u != NULL, "malloc");
    if (x0_in != NULL) {
        x0 = (double *)malloc(sizeof(double) * NHMPC_NX);
        FUZZ_CHECK(x0 != NULL, "malloc");
        memcpy(x0, x0_in, sizeof(double) * NHMPC_NX);
    }
    memset(&info, 0xA5, sizeof info);
    for (i = 0; i < NHMPC_NU; ++i) u[i] = NAN;
    st = nhmpc_solve(h, x0, u_out, ip);
    check_status(st, "nhmpc_solve");
    if (trace) trace_solve("solve", x0_in, st, ip != NULL ? info.iterations : -1, u_out);
    free(x0);
    if (ip != NULL) { /* info is written whatever the path (its bytes were 0xA5 before) */
        FUZZ_CHECK(info.status == st, "info.status %d != return %d", info.status, st);
        FUZZ_CHECK(isfinite(info.solve_time) && info.solve_time >= 0.0, "info.solve_time %g", info.solve_time);
        FUZZ_CHECK(info.iterations >= 0, "info.iterations %d", info.iterations);
    }
    if (u_out == NULL) {
        FUZZ_CHECK(st == NHMPC_NULL_ARGUMENT, "nhmpc_solve(u0_out = NULL) returned %d", st);
        free(u);
        return st;
    }
    for (i = 0; i < NHMPC_NU; ++i) {
        FUZZ_CHECK(isfinite(u[i]), "u0_out[%d] = %g not finite (status %d)", i, u[i], st);
        FUZZ_CHECK(u[i] >= u_lb[i] && u[i] <= u_ub[i], "u0_out[%d] = %.17g outside [%g, %g] (status %d)", i, u[i],
                   u_lb[i], u_ub[i], st);
    }
    if (h == NULL || x0_in == NULL) {
        FUZZ_CHECK(st == NHMPC_NULL_ARGUMENT, "nhmpc_solve(NULL handle or x0) returned %d", st);
    } else if (!x0_finite) {
        FUZZ_CHECK(st == NHMPC_INVALID_X0, "non-finite x0 returned %d", st);
    } else {
        FUZZ_CHECK(st != NHMPC_INVALID_X0 && st != NHMPC_NULL_ARGUMENT && st != NHMPC_NO_SOLUTION
                   && st != NHMPC_OUT_OF_MEMORY, "finite x0 returned %d", st);
#ifdef FUZZ_X_LB
        { /* the documented acceptance rule: outside the box by more than TOL * max(1, |bound|) */
            static const double lb[NHMPC_NX] = FUZZ_X_LB, ub[NHMPC_NX] = FUZZ_X_UB;
            int outside = 0;
            for (i = 0; i < NHMPC_NX; ++i) {
                double tl = NHMPC_X0_BOUND_TOL * (fabs(lb[i]) > 1.0 ? fabs(lb[i]) : 1.0);
                double tu = NHMPC_X0_BOUND_TOL * (fabs(ub[i]) > 1.0 ? fabs(ub[i]) : 1.0);
                outside |= x0_in[i] < lb[i] - tl || x0_in[i] > ub[i] + tu;
            }
            if (outside) FUZZ_CHECK(st == NHMPC_X0_OUT_OF_BOUNDS, "x0 outside the state box returned %d", st);
            else FUZZ_CHECK(st != NHMPC_X0_OUT_OF_BOUNDS, "x0 inside the accepted box was rejected");
        }
#endif
    }
    /* the safe-input policy of nhmpc.h, modelled: on success u0_out is the new plan's first
     * input; on failure the next input of the last successful plan (one stage further for
     * each consecutive failure), or u_ref once the plan is used up, clipped to the box */
    if (st == NHMPC_OK || st == NHMPC_OK_ACCEPTABLE) {
        int tr;
        FUZZ_CHECK(h != NULL && sl != NULL, "success without a handle");
        tr = nhmpc_get_trajectory(h, NULL, sl->plan);
        FUZZ_CHECK(tr == NHMPC_OK, "get_trajectory after a successful solve returned %d", tr);
#ifdef FUZZ_X_LB
        { /* an accepted x0 is solved as its projection onto the box widened by the solver margin:
           * the plan starts inside that */
            static const double lb[NHMPC_NX] = FUZZ_X_LB, ub[NHMPC_NX] = FUZZ_X_UB;
            double *xs = (double *)malloc(sizeof(double) * NHMPC_N_STATES * NHMPC_NX);
            FUZZ_CHECK(xs != NULL, "malloc");
            FUZZ_CHECK(nhmpc_get_trajectory(h, xs, NULL) == NHMPC_OK, "get_trajectory(x) failed");
            for (i = 0; i < NHMPC_NX; ++i) {
                double slack = (NHMPC_X0_SOLVER_MARGIN + 1e-9) * (fabs(lb[i]) > 1.0 ? fabs(lb[i]) : 1.0);
                double slack_ub = (NHMPC_X0_SOLVER_MARGIN + 1e-9) * (fabs(ub[i]) > 1.0 ? fabs(ub[i]) : 1.0);
                FUZZ_CHECK(xs[i] >= lb[i] - slack && xs[i] <= ub[i] + slack_ub,
                           "the plan starts at x[%d] = %.17g outside [%g, %g]", i, xs[i], lb[i], ub[i]);
            }
            free(xs);
        }
#endif
        for (i = 0; i < NHMPC_NU; ++i)
            FUZZ_CHECK(u[i] == nhmpc_clip(sl->plan[i], u_lb[i], u_ub[i]), "u0_out[%d] = %.17g is not the plan's first input %.17g",
                       i, u[i], sl->plan[i]);
        sl->ever_ok = 1;
        sl->failures = 0;
    } else {
        long k = sl != NULL ? 1 + sl->failures : 0;
        int from_plan = sl != NULL && sl->ever_ok && k < NHMPC_M;
        for (i = 0; i < NHMPC_NU; ++i) {
            double expect = nhmpc_clip(from_plan ? sl->plan[k * NHMPC_NU + i] : fuzz_u_ref[i], u_lb[i], u_ub[i]);
            FUZZ_CHECK(u[i] == expect, "safe input u0_out[%d] = %.17g, expected %.17g (%s, failure %ld, status %d)", i, u[i],
                       expect, from_plan ? "from the plan" : "no plan left", k, st);
        }
        if (sl != NULL && sl->ever_ok) sl->failures++;
    }
    if (u_copy != NULL) memcpy(u_copy, u, sizeof(double) * NHMPC_NU);
    free(u);
    return st;
}

static void op_solve(reader *r)
{
    uint8_t flags = rd_u8(r);
    slot *sl = &slots[(flags >> 4) % NSLOT];
    double x0[NHMPC_NX];
    nhmpc_solver *h = (flags & 1) ? NULL : sl->h;
    rd_state(r, x0);
    if (solves_left-- <= 0) return;
    solve_and_check(h != NULL ? sl : NULL, h, (flags & 2) ? NULL : x0, (flags & 4) != 0, (flags & 8) != 0, NULL);
}

/* a short closed loop on the generated RK4 model step from a near-real state */
static void op_closed_loop(reader *r)
{
    uint8_t a = rd_u8(r), steps = (uint8_t)(1 + rd_u8(r) % 8);
    slot *sl = &slots[a % NSLOT];
    const double *arg[NHMPC_STEP_SZ_ARG];
    double *res[NHMPC_STEP_SZ_RES];
    int iw[NHMPC_STEP_SZ_IW > 0 ? NHMPC_STEP_SZ_IW : 1];
    double work[NHMPC_STEP_SZ_W > 0 ? NHMPC_STEP_SZ_W : 1];
    double u[NHMPC_NU], x_next[NHMPC_NX];
    int k, i;
    if (sl->h == NULL) return;
    if (a & 0x80) { /* restart near the hanging state */
        double scale = perturb_scale[rd_u8(r) % 8];
        for (i = 0; i < NHMPC_NX; ++i) sl->x[i] = (i == 1 ? PI : 0.0) + scale * ((double)(int16_t)rd_u16(r) / 32768.0);
    }
    for (k = 0; k < steps && solves_left-- > 0; ++k) {
        solve_and_check(sl, sl->h, sl->x, 0, 0, u);
        arg[0] = sl->x;
        arg[1] = u;
        res[0] = x_next;
        if (nhmpc_step(arg, res, iw, work, 0) != 0) break;
        /* a disturbance from the bytes, as a real plant would have */
        for (i = 0; i < NHMPC_NX; ++i) sl->x[i] = x_next[i] + perturb_scale[rd_u8(r) % 8] * 1e-2 * ((double)(int8_t)rd_u8(r) / 128.0);
    }
}

static void op_set_option(reader *r)
{
    uint8_t flags = rd_u8(r), which = rd_u8(r);
    slot *sl = &slots[flags % NSLOT];
    nhmpc_solver *h = (flags & 0x80) ? NULL : sl->h;
    char raw[72];
    const char *name;
    double v;
    int st, expect;
    switch ((flags >> 3) & 3) {
    case 0:
    case 1: name = options[which % N_VALID].name; break;
    case 2: name = invalid_names[which % N_INVALID]; break;
    default: { /* arbitrary bytes, NUL-terminated */
        size_t len = which % (sizeof raw), i;
        for (i = 0; i < len; ++i) raw[i] = (char)rd_u8(r);
        raw[len] = '\0';
        name = raw;
        break;
    }
    }
    if (flags & 0x40) name = NULL;
    v = rd_option_value(r);
    st = nhmpc_set_option(h, name, v);
    check_status(st, "nhmpc_set_option");
    FUZZ_CHECK(st == NHMPC_OK || st == NHMPC_INVALID_OPTION || st == NHMPC_NULL_ARGUMENT, "nhmpc_set_option: %d", st);
    if (h == NULL || name == NULL) {
        FUZZ_CHECK(st == NHMPC_NULL_ARGUMENT, "nhmpc_set_option(NULL) returned %d", st);
        return;
    }
    expect = option_expected(name, v);
    if (expect) FUZZ_CHECK(st == NHMPC_OK, "set_option(\"%s\", %.17g) refused: %d", name, v, st);
    else FUZZ_CHECK(st == NHMPC_INVALID_OPTION, "set_option(\"%s\", %.17g) returned %d", name, v, st);
    if (st == NHMPC_OK) {
        if (strcmp(name, "print_level") == 0) sl->verbose = v > 0;
        /* keep every execution bounded */
        if ((strcmp(name, "max_iter") == 0 && v > FUZZ_MAX_ITER) || (strcmp(name, "max_cpu_time") == 0 && v > FUZZ_MAX_CPU_TIME))
            apply_caps(h);
#ifdef FUZZ_DETERMINISTIC
        if (strcmp(name, "max_cpu_time") == 0 || strcmp(name, "max_wall_time") == 0)
            FUZZ_CHECK(nhmpc_set_option(h, name, FUZZ_MAX_CPU_TIME) == NHMPC_OK, "time limit reset refused");
#endif
    }
}

static void op_trajectory(reader *r)
{
    uint8_t flags = rd_u8(r);
    slot *sl = &slots[flags % NSLOT];
    const nhmpc_solver *h = (flags & 0x80) ? NULL : sl->h;
    /* exact sizes on the heap: ASan reports any write past them */
    double *xo = (flags & 0x20) ? NULL : (double *)malloc(sizeof(double) * NHMPC_N_STATES * NHMPC_NX);
    double *uo = (flags & 0x40) ? NULL : (double *)malloc(sizeof(double) * NHMPC_M * NHMPC_NU);
    int st = nhmpc_get_trajectory(h, xo, uo), i;
    check_status(st, "nhmpc_get_trajectory");
    FUZZ_CHECK(st == NHMPC_OK || st == NHMPC_NULL_ARGUMENT || st == NHMPC_NO_SOLUTION, "nhmpc_get_trajectory: %d", st);
    if (h == NULL) FUZZ_CHECK(st == NHMPC_NULL_ARGUMENT, "get_trajectory(NULL) returned %d", st);
    if (h != NULL && sl->ever_ok) FUZZ_CHECK(st == NHMPC_OK, "get_trajectory after a successful solve returned %d", st);
    if (h != NULL && !sl->ever_ok) FUZZ_CHECK(st == NHMPC_NO_SOLUTION, "get_trajectory without a solution returned %d", st);
    if (st == NHMPC_OK) {
        if (xo != NULL)
            for (i = 0; i < NHMPC_N_STATES * NHMPC_NX; ++i) FUZZ_CHECK(isfinite(xo[i]), "trajectory x[%d] = %g", i, xo[i]);
        if (uo != NULL)
            for (i = 0; i < NHMPC_M * NHMPC_NU; ++i) FUZZ_CHECK(isfinite(uo[i]), "trajectory u[%d] = %g", i, uo[i]);
    }
    free(xo);
    free(uo);
}

static void op_reset(reader *r)
{
    uint8_t flags = rd_u8(r);
    slot *sl = &slots[flags % NSLOT];
    nhmpc_solver *h = (flags & 0x80) ? NULL : sl->h;
    int st = nhmpc_reset(h);
    check_status(st, "nhmpc_reset");
    FUZZ_CHECK(st == (h == NULL ? NHMPC_NULL_ARGUMENT : NHMPC_OK), "nhmpc_reset: %d", st);
    if (h != NULL) {
        sl->ever_ok = 0;
        sl->failures = 0;
    }
}

static void op_free(reader *r)
{
    uint8_t flags = rd_u8(r);
    slot *sl = &slots[flags % NSLOT];
    int st = nhmpc_free(sl->h); /* an empty slot passes NULL: documented as accepted */
    FUZZ_CHECK(st == NHMPC_OK, "nhmpc_free: %d", st);
    sl->h = NULL;
    sl->ever_ok = 0;
    sl->failures = 0;
    sl->verbose = 0;
    if (flags & 1) FUZZ_CHECK(nhmpc_free(NULL) == NHMPC_OK, "nhmpc_free(NULL)"); /* "double free" via NULL */
}

static void op_misc(reader *r)
{
    uint8_t flags = rd_u8(r);
    double lb[NHMPC_NU + 1], ub[NHMPC_NU + 1];
    int st;
    lb[NHMPC_NU] = ub[NHMPC_NU] = 777.0;
    st = nhmpc_get_input_bounds((flags & 1) ? NULL : lb, (flags & 2) ? NULL : ub);
    check_status(st, "nhmpc_get_input_bounds");
    FUZZ_CHECK(st == ((flags & 3) ? NHMPC_NULL_ARGUMENT : NHMPC_OK), "nhmpc_get_input_bounds: %d", st);
    FUZZ_CHECK(lb[NHMPC_NU] == 777.0 && ub[NHMPC_NU] == 777.0, "get_input_bounds wrote past NU");
    st = nhmpc_init(NULL);
    FUZZ_CHECK(st == NHMPC_NULL_ARGUMENT, "nhmpc_init(NULL): %d", st);
    FUZZ_CHECK(nhmpc_status_name((int)(int8_t)flags) != NULL, "nhmpc_status_name");
}

int LLVMFuzzerInitialize(int *argc, char ***argv)
{
    FILE *f;
    (void)argc;
    (void)argv;
    FUZZ_CHECK(nhmpc_get_input_bounds(u_lb, u_ub) == NHMPC_OK, "nhmpc_get_input_bounds");
    {
        size_t i;
        for (i = 0; i < N_INVALID; ++i) FUZZ_CHECK(find_option(invalid_names[i]) == NULL, "\"%s\" is an option", invalid_names[i]);
    }
#ifdef FUZZ_U_LB
    { /* the input box of the API is the build's (manifest.json) */
        static const double lb[NHMPC_NU] = FUZZ_U_LB, ub[NHMPC_NU] = FUZZ_U_UB;
        int i;
        for (i = 0; i < NHMPC_NU; ++i) FUZZ_CHECK(u_lb[i] == lb[i] && u_ub[i] == ub[i], "input bounds differ from manifest.json");
    }
#endif
    trace = getenv("FUZZ_NHMPC_TRACE") != NULL;
    /* stdout goes to an anonymous temporary file: whatever IPOPT/MUMPS print is counted */
    fflush(stdout);
    f = tmpfile();
    if (f != NULL && dup2(fileno(f), 1) >= 0) stdout_fd_is_file = 1;
    return 0;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    reader r = {data, size, 0};
    int ops = 0, i;
    static const char *const names[] = {"init", "solve", "closed_loop", "set_option", "trajectory", "reset", "free", "misc"};
    memset(slots, 0, sizeof slots);
    solves_left = FUZZ_MAX_SOLVES;
    if (stdout_fd_is_file) truncate_stdout();
    /* most inputs want a live handle: slot 0 starts initialised unless the first byte says no */
    if (size == 0 || (data[0] & 0x80) == 0) op_init(&slots[0]);
    if (size > 0) r.pos = 1;
    while (r.pos < r.n && ops++ < MAX_OPS) {
        uint8_t op = rd_u8(&r);
        switch (op % 8) {
        case 0: op_init(&slots[(op >> 3) % NSLOT]); break;
        case 1: op_solve(&r); break;
        case 2: op_closed_loop(&r); break;
        case 3: op_set_option(&r); break;
        case 4: op_trajectory(&r); break;
        case 5: op_reset(&r); break;
        case 6: op_free(&r); break;
        default: op_misc(&r); break;
        }
        check_quiet(names[op % 8]);
    }
    for (i = 0; i < NSLOT; ++i) {
        FUZZ_CHECK(nhmpc_free(slots[i].h) == NHMPC_OK, "nhmpc_free");
        slots[i].h = NULL;
    }
    return 0;
}
