/* Two generated controllers in one C program: the neural horizon controller "nh" and a
 * baseline "base" (say, a fallback), each built with its own --name, so their symbols never clash.
 *
 *     nhcodegen build --name nh -o build/nh
 *     nhcodegen build --name base --controller baseline --horizon 30 --tail 0 -o build/base
 *     cc -std=c99 examples/two_controllers/main.c \
 *        $(PKG_CONFIG_PATH=build/nh:build/base pkg-config --cflags --libs nh base) -o two_controllers
 *
 * Both run the pendulum's swing-up against the same plant, the generated RK4 step of the model
 * (nh_step); the program prints each closed loop's cost J and exits 0 when both stay feasible.
 * The shared runtime (libnhmpc_runtime.a) is the same in both build directories: it links once. */
#include <stdio.h>

#include "base.h"
#include "nh.h"
#include "nh_functions.h"

#if NH_NX != BASE_NX || NH_NU != BASE_NU
#error "the two controllers must be built for the same problem"
#endif
#define NX NH_NX
#define NU NH_NU
#define STEPS 250
#define PI 3.14159265358979323846

/* the pendulum's stage cost (x' Q x + u' R u, reference 0): diag Q = (1, 1, 1e-5, 1e-5), R = 1e-5 */
static const double q_diag[NX] = {1.0, 1.0, 1e-5, 1e-5}, r_diag[NU] = {1e-5};

/* x <- one sampling period of the plant under input u */
static int plant(double *x, const double *u)
{
    const double *arg[NH_STEP_SZ_ARG];
    double *res[NH_STEP_SZ_RES], x_next[NX];
    int iw[NH_STEP_SZ_IW > 0 ? NH_STEP_SZ_IW : 1], i;
    double work[NH_STEP_SZ_W > 0 ? NH_STEP_SZ_W : 1];
    arg[0] = x;
    arg[1] = u;
    res[0] = x_next;
    if (nh_step(arg, res, iw, work, 0) != 0) return 0;
    for (i = 0; i < NX; ++i) x[i] = x_next[i];
    return 1;
}

/* swing_up_<prefix>(&cost): the closed loop of one controller; 1 if every solve succeeded */
#define DEFINE_SWING_UP(prefix)                                                                    \
    static int swing_up_##prefix(double *cost)                                                     \
    {                                                                                              \
        prefix##_solver *s = NULL;                                                                 \
        prefix##_info info;                                                                        \
        double x[NX] = {0.0, PI, 0.0, 0.0}, u[NU];                                                 \
        int t, i, ok = 1;                                                                          \
        *cost = 0.0;                                                                               \
        if (prefix##_init(&s) != NHMPC_OK) return 0;                                               \
        for (t = 0; t < STEPS && ok; ++t) {                                                        \
            int status = prefix##_solve(s, x, u, &info); /* u is safe whatever the status */       \
            ok = status == NHMPC_OK || status == NHMPC_OK_ACCEPTABLE;                              \
            if (!ok) fprintf(stderr, #prefix " step %d: %s\n", t, nhmpc_status_name(status));      \
            for (i = 0; ok && i < NX; ++i) *cost += q_diag[i] * x[i] * x[i];                       \
            for (i = 0; ok && i < NU; ++i) *cost += r_diag[i] * u[i] * u[i];                       \
            if (ok && !plant(x, u)) ok = 0;                                                        \
        }                                                                                          \
        prefix##_free(s);                                                                          \
        return ok;                                                                                 \
    }

DEFINE_SWING_UP(nh)
DEFINE_SWING_UP(base)

int main(void)
{
    double j_nh, j_base;
    int ok_nh = swing_up_nh(&j_nh), ok_base = swing_up_base(&j_base);
    printf("# nh (M %d, tail %d) feasible %d J %.10f\n", NH_M, NH_TAIL, ok_nh, j_nh);
    printf("# base (M %d, tail %d) feasible %d J %.10f\n", BASE_M, BASE_TAIL, ok_base, j_base);
    return ok_nh && ok_base ? 0 : 1;
}
