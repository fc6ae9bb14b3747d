/* C tests of the KKT solver behind MA27's interface (run by ctest): random OCP-shaped KKT
 * matrices [H J'; J 0] (H positive definite and block diagonal, J banded like dynamics),
 * solved in the given stage-wise order and in the solver's own minimum-degree order;
 * residuals, inertia (n_x positive, m negative), a singular matrix, short workspaces. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "nhmpc_kkt.h"

static int failures = 0;
#define CHECK(cond) do { if (!(cond)) { fprintf(stderr, "%s:%d: CHECK(%s) failed\n", __FILE__, __LINE__, #cond); ++failures; } } while (0)

#define STAGES 6
#define NXS 3                          /* states per stage */
#define NV (STAGES * NXS)              /* primal variables */
#define NC (STAGES * NXS)              /* x_0 = p and x_{k+1} = A x_k */
#define N (NV + NC)
#define MAXNZ 2000

static unsigned long rng = 12345u;
static double uniform(void)
{
    rng = rng * 6364136223846793005ul + 1442695040888963407ul;
    return (double)((rng >> 11) & 0xFFFFFFFFFFFFFul) / 4503599627370496.0 - 0.5;
}

typedef struct {
    int nz, irn[MAXNZ], icn[MAXNZ];
    double a[MAXNZ];
} triplets;

static void add(triplets *t, int r, int c, double v)
{
    t->irn[t->nz] = r + 1; /* Fortran indices */
    t->icn[t->nz] = c + 1;
    t->a[t->nz++] = v;
}

/* KKT of min sum x_k' H_k x_k s.t. x_0 = p, x_{k+1} = A_k x_k; rows: variables, then constraints. */
static void ocp_kkt(triplets *t, int singular)
{
    int k, i, j;
    t->nz = 0;
    for (k = 0; k < STAGES; ++k)
        for (i = 0; i < NXS; ++i) {
            for (j = 0; j <= i; ++j) add(t, k * NXS + i, k * NXS + j, i == j ? 2.0 + uniform() : 0.3 * uniform());
            add(t, k * NXS + i, k * NXS + i, 0.5); /* a duplicate (IPOPT's W + Sigma): summed */
        }
    for (i = 0; i < NXS; ++i) add(t, NV + i, i, 1.0);
    for (k = 0; k + 1 < STAGES; ++k)
        for (i = 0; i < NXS; ++i) {
            for (j = 0; j < NXS; ++j) add(t, NV + (k + 1) * NXS + i, k * NXS + j, uniform());
            add(t, NV + (k + 1) * NXS + i, (k + 1) * NXS + i, -1.0);
        }
    for (i = 0; i < NC; ++i) add(t, NV + i, NV + i, 0.0); /* IPOPT keeps the zero diagonal in the pattern */
    if (singular) /* the last constraint row repeated: J loses rank */
        for (j = 0; j < t->nz; ++j)
            if (t->irn[j] == NV + NC - 1 + 1 && t->icn[j] <= NV) t->a[j] = 0.0;
}

static void multiply(const triplets *t, const double *x, double *y)
{
    int k;
    memset(y, 0, sizeof(double) * N);
    for (k = 0; k < t->nz; ++k) {
        int r = t->irn[k] - 1, c = t->icn[k] - 1;
        y[r] += t->a[k] * x[c];
        if (r != c) y[c] += t->a[k] * x[r];
    }
}

/* analyse, factorise, solve; returns MA27's IFLAG of the factorisation */
static int solve(const triplets *t, const double *b, double *x, int *negative, double *residual)
{
    int icntl[30], info[20], ikeep[3 * N], iw1[2 * N], nsteps = 0, maxfrt = 0, n = N, nz = t->nz, iflag = 0;
    double cntl[5], ops, *a, w[N], y[N];
    int *iw, liw, la, i;
    nhmpc_kkt_ma27id(icntl, cntl);
    liw = 2 * nz + 3 * n + 1;
    iw = (int *)malloc(sizeof(int) * (size_t)liw);
    nhmpc_kkt_ma27ad(&n, &nz, t->irn, t->icn, iw, &liw, ikeep, iw1, &nsteps, &iflag, icntl, cntl, info, &ops);
    CHECK(info[0] == 0);
    free(iw);
    liw = info[5];
    la = info[4];
    iw = (int *)malloc(sizeof(int) * (size_t)liw);
    a = (double *)malloc(sizeof(double) * (size_t)la);
    memcpy(a, t->a, sizeof(double) * (size_t)nz);
    nhmpc_kkt_ma27bd(&n, &nz, t->irn, t->icn, a, &la, iw, &liw, ikeep, &nsteps, &maxfrt, iw1, icntl, cntl, info);
    *negative = info[14];
    if (info[0] == 0) {
        CHECK(maxfrt >= n && nsteps >= n);
        memcpy(x, b, sizeof(double) * N);
        nhmpc_kkt_ma27cd(&n, a, &la, iw, &liw, w, &maxfrt, x, iw1, &nsteps, icntl, cntl);
        multiply(t, x, y);
        *residual = 0.0;
        for (i = 0; i < N; ++i) *residual = fmax(*residual, fabs(y[i] - b[i]));
    }
    free(iw);
    free(a);
    return info[0];
}

int main(void)
{
    static triplets t;
    double b[N], x[N], residual = 1.0;
    int negative = -1, i, k, trial, order[N], m = 0;
    /* the stage-wise (Riccati) order, last stage first: x_k, then the rows defining x_k */
    for (k = STAGES - 1; k >= 0; --k) {
        for (i = 0; i < NXS; ++i) order[m++] = k * NXS + i;
        for (i = 0; i < NXS; ++i) order[m++] = NV + k * NXS + i;
    }
    for (i = 0; i < N; ++i) b[i] = uniform();
    for (trial = 0; trial < 2; ++trial) {
        if (trial == 0) {
            nhmpc_kkt_set_order(order, N);
        } else {
            nhmpc_kkt_set_order(NULL, 0); /* the solver's own order: multipliers wait for their variables */
            nhmpc_kkt_set_classes(NV, NC, 0);
        }
        ocp_kkt(&t, 0);
        CHECK(solve(&t, b, x, &negative, &residual) == 0);
        CHECK(residual < 1e-10);
        CHECK(negative == NC); /* inertia of [H J'; J 0] with H > 0 and J of full rank */
        ocp_kkt(&t, 1);
        CHECK(solve(&t, b, x, &negative, &residual) == -5); /* MA27's "singular" */
    }
    /* an order that is not a permutation is ignored (minimum degree instead) */
    order[1] = order[0];
    nhmpc_kkt_set_order(order, N);
    ocp_kkt(&t, 0);
    CHECK(solve(&t, b, x, &negative, &residual) == 0 && residual < 1e-10 && negative == NC);
    {   /* workspaces shorter than asked for: MA27's -3 / -4 with the size needed, no write */
        int icntl[30], info[20], ikeep[3 * N], iw1[2 * N], nsteps, maxfrt, n = N, nz = t.nz, iflag = 0, liw = 10, la = 10;
        int iw[10];
        double cntl[5], ops, a[10];
        int *iwa = (int *)malloc(sizeof(int) * (size_t)(2 * nz + 3 * n + 1));
        nhmpc_kkt_ma27id(icntl, cntl);
        nhmpc_kkt_ma27ad(&n, &nz, t.irn, t.icn, iwa, &liw, ikeep, iw1, &nsteps, &iflag, icntl, cntl, info, &ops);
        free(iwa);
        nhmpc_kkt_ma27bd(&n, &nz, t.irn, t.icn, a, &la, iw, &liw, ikeep, &nsteps, &maxfrt, iw1, icntl, cntl, info);
        CHECK(info[0] == -3 && info[1] > liw);
    }
    if (failures == 0) printf("test_kkt: all checks passed\n");
    return failures == 0 ? 0 : 1;
}
