/* Firmware example: the generated pendulum controller linked as a plain static library.
 *
 * No Python anywhere: this program includes nhmpc.h, links libnhmpc.a, libnhmpc_runtime.a, -lipopt, -lstdc++, -lm and -ldl,
 * and runs the paper's 250-step swing-up against its own RK4 model of the cart-pole
 * (written here by hand, independently of the generated code), as firmware would
 * against the real plant. Build it with CMake (see CMakeLists.txt beside this file) or:
 *
 *     cc -std=c99 -O2 -I BUILD_DIR -I /usr/include/coin firmware_pendulum.c \
 *        BUILD_DIR/libnhmpc.a BUILD_DIR/libnhmpc_runtime.a -lipopt -lstdc++ -lm -ldl -o firmware_pendulum
 *
 * Output: one CSV line per step, then "# key value" summary lines. Exit status 0 when
 * the swing-up stays feasible and ends within 0.01 of the origin. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "nhmpc.h"

#if NHMPC_NX != 4 || NHMPC_NU != 1
#error "this example drives the cart-pole (4 states, 1 input); build the pendulum controller"
#endif

#define CART_MASS 1.0
#define POLE_MASS 0.1
#define POLE_LENGTH 0.8
#define GRAVITY 9.81
#define SUBSTEPS 4
#define STEPS 250
#define PI 3.14159265358979323846

/* x = [p, theta, v, omega], theta = 0 upright (the physically correct equations) */
static void cartpole(const double *x, double force, double *dx)
{
    double th = x[1], om = x[3], s = sin(th), c = cos(th);
    double mu2 = CART_MASS + POLE_MASS - POLE_MASS * c * c;
    dx[0] = x[2];
    dx[1] = om;
    dx[2] = (-POLE_LENGTH * POLE_MASS * s * om * om + force + GRAVITY * POLE_MASS * c * s) / mu2;
    dx[3] = (-POLE_LENGTH * POLE_MASS * c * s * om * om + force * c + (CART_MASS + POLE_MASS) * GRAVITY * s)
            / (POLE_LENGTH * mu2);
}

static void rk4_step(double *x, double force, double ts)
{
    double h = ts / SUBSTEPS, k1[4], k2[4], k3[4], k4[4], tmp[4];
    int n, i;
    for (n = 0; n < SUBSTEPS; ++n) {
        cartpole(x, force, k1);
        for (i = 0; i < 4; ++i) tmp[i] = x[i] + 0.5 * h * k1[i];
        cartpole(tmp, force, k2);
        for (i = 0; i < 4; ++i) tmp[i] = x[i] + 0.5 * h * k2[i];
        cartpole(tmp, force, k3);
        for (i = 0; i < 4; ++i) tmp[i] = x[i] + h * k3[i];
        cartpole(tmp, force, k4);
        for (i = 0; i < 4; ++i) x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
}

int main(void)
{
    static const double q[4] = {1.0, 1.0, 1e-5, 1e-5}, r = 1e-5;
    double x[4] = {0.0, PI, 0.0, 0.0}, u[NHMPC_NU], cost = 0.0, total = 0.0, worst = 0.0, final_norm = 0.0;
    nhmpc_solver *solver = NULL;
    nhmpc_info info;
    int t, i, status, failed_at = -1;

    status = nhmpc_init(&solver);
    if (status != NHMPC_OK) {
        fprintf(stderr, "nhmpc_init: %s\n", nhmpc_status_name(status));
        return 2;
    }
    printf("step,status,iterations,solve_ms,p,theta,v,omega,F\n");
    for (t = 0; t < STEPS; ++t) {
        status = nhmpc_solve(solver, x, u, &info); /* u is safe to apply whatever the status */
        total += info.solve_time;
        if (info.solve_time > worst) worst = info.solve_time;
        printf("%d,%s,%d,%.4f,%.9f,%.9f,%.9f,%.9f,%.9f\n", t, nhmpc_status_name(status), info.iterations,
               1e3 * info.solve_time, x[0], x[1], x[2], x[3], u[0]);
        if (status != NHMPC_OK && status != NHMPC_OK_ACCEPTABLE) {
            failed_at = t;
            break;
        }
        for (i = 0; i < 4; ++i) cost += q[i] * x[i] * x[i];
        cost += r * u[0] * u[0];
        rk4_step(x, u[0], NHMPC_TS);
    }
    for (i = 0; i < 4; ++i) final_norm = fabs(x[i]) > final_norm ? fabs(x[i]) : final_norm;
    printf("# controller_tail %d\n# steps_taken %d\n# feasible %d\n# cost %.10f\n", NHMPC_TAIL,
           failed_at < 0 ? STEPS : failed_at, failed_at < 0, cost);
    printf("# mean_solve_ms %.4f\n# max_solve_ms %.4f\n# final_state_inf_norm %.6g\n",
           1e3 * total / (failed_at < 0 ? STEPS : failed_at + 1), 1e3 * worst, final_norm);
    nhmpc_free(solver);
    return (failed_at < 0 && final_norm < 0.01) ? 0 : 1;
}
