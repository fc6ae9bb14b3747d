"""Two controller handles used from two threads give the results of sequential use."""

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
                    str(src), str(nh_build / "libnhmpc.a"), str(nh_build / "libnhmpc_runtime.a"), "-lipopt", "-lstdc++", "-lm", "-pthread", "-o", str(exe)], check=True)
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "IDENTICAL" in proc.stdout, proc.stdout + proc.stderr
