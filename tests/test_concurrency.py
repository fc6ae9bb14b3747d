"""Two controller handles used from two threads give the results of sequential use."""

import os
import subprocess
import threading

import numpy as np

from nhcodegen.bind import CController
from nhcodegen.simulate import run_closed_loop


def _loop(build, problem, steps, x_init, out, key):
    with CController(build) as c:
        r = run_closed_loop(problem, c, steps=steps, x_init=x_init)
        out[key] = (r.states, r.inputs, r.iterations)


def test_two_threads_through_cffi_equal_sequential(nh_build, pendulum):
    starts = {"a": pendulum.x_init, "b": pendulum.x_init + np.array([0.3, -0.2, 0.0, 0.5])}
    sequential, threaded = {}, {}
    for k, x0 in starts.items():
        _loop(nh_build, pendulum, 80, x0, sequential, k)
    threads = [threading.Thread(target=_loop, args=(nh_build, pendulum, 80, x0, threaded, k)) for k, x0 in starts.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in starts:
        for seq, thr in zip(sequential[k], threaded[k]):
            np.testing.assert_array_equal(seq, thr)


C_THREADS = r"""
#include <pthread.h>
#include <stdio.h>
#include <string.h>
#include "nhmpc.h"
#include "nhmpc_functions.h"
#define STEPS 60
typedef struct { double x0[NHMPC_NX]; double u[STEPS]; } job;
static void *run(void *arg) {
    job *j = (job *)arg; nhmpc_solver *s; nhmpc_info info; double x[NHMPC_NX], xn[NHMPC_NX], u[NHMPC_NU];
    const double *a[NHMPC_STEP_SZ_ARG]; double *r[NHMPC_STEP_SZ_RES]; int iw[NHMPC_STEP_SZ_IW + 1]; double w[NHMPC_STEP_SZ_W + 1];
    int t;
    if (nhmpc_init(&s) != 0) return NULL;
    memcpy(x, j->x0, sizeof x);
    for (t = 0; t < STEPS; ++t) {
        nhmpc_solve(s, x, u, &info);
        j->u[t] = u[0];
        a[0] = x; a[1] = u; r[0] = xn;
        nhmpc_step(a, r, iw, w, 0);
        memcpy(x, xn, sizeof x);
    }
    nhmpc_free(s);
    return NULL;
}
int main(void) {
    job seq[2], par[2];
    pthread_t th[2];
    int k, t;
    double starts[2][4] = {{0, 3.14159265358979, 0, 0}, {0.3, 2.9, 0, 0.5}};
    for (k = 0; k < 2; ++k) { memcpy(seq[k].x0, starts[k], sizeof starts[k]); memcpy(par[k].x0, starts[k], sizeof starts[k]); run(&seq[k]); }
    for (k = 0; k < 2; ++k) pthread_create(&th[k], NULL, run, &par[k]);
    for (k = 0; k < 2; ++k) pthread_join(th[k], NULL);
    for (k = 0; k < 2; ++k) for (t = 0; t < STEPS; ++t) if (seq[k].u[t] != par[k].u[t]) { printf("DIFFER %d %d\n", k, t); return 1; }
    printf("IDENTICAL\n");
    return 0;
}
"""


def test_two_threads_in_c_equal_sequential(nh_build, tmp_path):
    src = tmp_path / "threads.c"
    src.write_text(C_THREADS)
    exe = tmp_path / "threads"
    subprocess.run(["gcc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-I", str(nh_build), "-I", "/usr/include/coin",
                    str(src), str(nh_build / "libnhmpc.a"), str(nh_build / "libnhmpc_runtime.a"), "-lipopt", "-lstdc++", "-lm", "-ldl", "-pthread", "-o", str(exe)], check=True)
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "IDENTICAL" in proc.stdout, proc.stdout + proc.stderr


C_OTHER_IPOPT = r"""
/* A program that links the controller and also solves a problem of its own with IPOPT, under
 * IPOPT's own max_cpu_time: the adapter's replacement of IPOPT's timers must not reach it. */
#define _XOPEN_SOURCE 700
#include <stdio.h>
#include <sys/resource.h>
#include "IpStdCInterface.h"
#include "nhmpc.h"
#define N 200
/* IPOPT 3.11 reads its clock as getrusage's user time, which some kernels advance only by whole
 * ticks: a gradient of the limited run burns user time until that clock has moved, so the limit
 * is exceeded whatever the clock's resolution. */
static int burn;
static double user_time(void)
{ struct rusage r; getrusage(RUSAGE_SELF, &r); return (double)r.ru_utime.tv_sec + 1e-6 * (double)r.ru_utime.tv_usec; }
static void burn_user_time(void)
{ volatile double sink = 0; double start = user_time(); while (user_time() < start + 1e-3) { int i; for (i = 0; i < 100000; ++i) sink += 1e-9 * i; } }
static Bool f(Index n, Number *x, Bool fresh, Number *obj, UserDataPtr data)
{ int i; double s = 0; (void)fresh; (void)data; for (i = 0; i < n; ++i) { double d = x[i] - 1; s += d * d * d * d + 0.01 * x[i] * x[i]; } *obj = s; return TRUE; }
static Bool grad(Index n, Number *x, Bool fresh, Number *g, UserDataPtr data)
{ int i; (void)fresh; (void)data; if (burn) burn_user_time(); for (i = 0; i < n; ++i) { double d = x[i] - 1; g[i] = 4 * d * d * d + 0.02 * x[i]; } return TRUE; }
static Bool cons(Index n, Number *x, Bool fresh, Index m, Number *g, UserDataPtr data)
{ (void)n; (void)x; (void)fresh; (void)m; (void)g; (void)data; return TRUE; }
static Bool jac(Index n, Number *x, Bool fresh, Index m, Index nele, Index *r, Index *c, Number *v, UserDataPtr data)
{ (void)n; (void)x; (void)fresh; (void)m; (void)nele; (void)r; (void)c; (void)v; (void)data; return TRUE; }
static Bool hess(Index n, Number *x, Bool fresh, Number of, Index m, Number *l, Bool fresh_l, Index nele, Index *r, Index *c,
                 Number *v, UserDataPtr data)
{
    int i; (void)fresh; (void)m; (void)l; (void)fresh_l; (void)nele; (void)data;
    for (i = 0; i < n; ++i) {
        if (v == NULL) { r[i] = i; c[i] = i; } else { double d = x[i] - 1; v[i] = of * (12 * d * d + 0.02); }
    }
    return TRUE;
}
static int solve_own(double max_cpu_time)
{
    Number lower[N], upper[N], x[N], obj;
    int i, status;
    IpoptProblem p;
    for (i = 0; i < N; ++i) { lower[i] = -10; upper[i] = 10; x[i] = -5; }
    p = CreateIpoptProblem(N, lower, upper, 0, NULL, NULL, 0, N, 0, f, cons, grad, jac, hess);
    AddIpoptNumOption(p, "max_cpu_time", max_cpu_time);
    AddIpoptIntOption(p, "print_level", 0);
    AddIpoptStrOption(p, "sb", "yes");
    status = IpoptSolve(p, x, NULL, &obj, NULL, NULL, NULL, NULL);
    FreeIpoptProblem(p);
    return status;
}
int main(void)
{
    nhmpc_solver *s = NULL;
    double x0[NHMPC_NX] = {0, 3.14159265358979, 0, 0}, u0[NHMPC_NU];
    nhmpc_info info;
    int controller, cut, free_run;
    if (nhmpc_init(&s) != NHMPC_OK) return 2;
    controller = nhmpc_solve(s, x0, u0, &info);
    burn = 1;
    cut = solve_own(1e-6);      /* IPOPT's own limit: Maximum_CpuTime_Exceeded (-4) */
    burn = 0;
    free_run = solve_own(1e6);  /* Solve_Succeeded (0) */
    printf("controller %d own-limited %d own-free %d\n", controller, cut, free_run);
    nhmpc_free(s);
    return controller == NHMPC_OK && cut == -4 && free_run == 0 ? 0 : 1;
}
"""


def test_ipopt_timers_are_replaced_only_inside_a_solve(nh_build, tmp_path):
    """The adapter answers IPOPT's CPU-time reads with 0 only during its own solves: a program
    that also uses IPOPT for its own problem keeps IPOPT's max_cpu_time."""
    src = tmp_path / "other.c"
    src.write_text(C_OTHER_IPOPT)
    exe = tmp_path / "other"
    subprocess.run(["gcc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-I", str(nh_build), "-I", "/usr/include/coin",
                    str(src), str(nh_build / "libnhmpc.a"), str(nh_build / "libnhmpc_runtime.a"), "-lipopt", "-lstdc++", "-lm", "-ldl",
                    "-o", str(exe)], check=True)
    env = {**os.environ, "LD_DEBUG": "bindings"}
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]
    assert "own-limited -4 own-free 0" in proc.stdout, proc.stdout
    # and IPOPT's reads were bound to the program's definitions all along
    assert any("`_ZN5Ipopt7CpuTimeEv'" in line and line.split(" to ")[1].lstrip().startswith(str(exe))
               for line in proc.stderr.splitlines() if " to " in line), proc.stderr[-2000:]
