/* Riccati interior point for the OCP QP of one SQP step (nhmpc_qp_riccati.h).
 *
 * Compiled two ways: as the runtime's generic solver (sizes from the struct), and included by a
 * generated controller with its sizes fixed at compile time (NHMPC_QP_NX, NHMPC_QP_NU, NHMPC_QP_N,
 * NHMPC_QP_NG and NHMPC_QP_NAME, the prefix of its two functions, which become static): the
 * compiler then unrolls and vectorises the small stage products, the dimensions being constants. */
#include "nhmpc_qp_riccati.h"

#ifdef NHMPC_QP_NAME
#define QP_NX(qp) ((void)(qp), NHMPC_QP_NX)
#define QP_NU(qp) ((void)(qp), NHMPC_QP_NU)
#define QP_N(qp) ((void)(qp), NHMPC_QP_N)
#define QP_NG(qp) ((void)(qp), NHMPC_QP_NG)
#define QP_API static
#define QP_JOIN2(a, b) a##b
#define QP_JOIN(a, b) QP_JOIN2(a, b)
#define QP_FN(name) QP_JOIN(NHMPC_QP_NAME, name)
#else
#define QP_NX(qp) ((qp)->nx)
#define QP_NU(qp) ((qp)->nu)
#define QP_N(qp) ((qp)->N)
#define QP_NG(qp) ((qp)->ng)
#define QP_API
#define QP_FN(name) nhmpc##name
#endif

#include <math.h>
#include <string.h>

#define QP_INF 1e19       /* |bound| at or beyond it: no bound */
#define QP_STEP_TAU 0.995 /* fraction of the step to the boundary */
#define QP_PIVOT_MIN 1e-14

typedef struct {
    int nz, ns, m, n_act, n_box, n_rows;
    int *idx;          /* inequality i: z index j (box, i < n_box) or nz + p (present row p, i >= n_box) */
    int *row;          /* present row p (one with a finite bound): its row of C */
    double *sgn, *bnd; /* its sign s and bound b: e_i = s (D_i z - b) >= 0 */
    double *rd;        /* the stationarity residual (zero in the states) */
    double *Ct, *wrow, *crow; /* the present rows of C, row-major (each contiguous); per-row sums of W and of Newton terms */
    double *t, *lam, *dt, *dlam, *rc, *re, *W;
    double *Ht, *q, *zp, *P, *p, *L, *K, *kff, *M1, *G, *v, *Cz, *Cdz;
} qp_work;

static int qp_m(int nx, int nu, int N, int ng) { return 2 * (N * (nx + nu) + nx + ng); }

QP_API int QP_FN(_ocpqp_work_size)(int nx, int nu, int N, int ng)
{
    int ns = nx + nu, nz = N * ns + nx, m = qp_m(nx, nu, N, ng);
    return 10 * m + nz + ng * nx + 2 * ng + (N + 1) * ns * ns + 2 * nz + (N + 1) * nx * nx + (N + 1) * nx + N * nu * nu + N * nu * nx + N * nu
           + nx * ns + ns * ns + ns + 2 * ng;
}

QP_API int QP_FN(_ocpqp_iwork_size)(int nx, int nu, int N, int ng) { return qp_m(nx, nu, N, ng) + ng; }

static void qp_layout(const nhmpc_ocpqp *qp, qp_work *w)
{
    int nx = QP_NX(qp), nu = QP_NU(qp), N = QP_N(qp), ng = QP_NG(qp);
    double *at = qp->work;
    w->ns = nx + nu;
    w->nz = N * w->ns + nx;
    w->m = qp_m(nx, nu, N, ng);
#define QP_TAKE(field, n) (w->field = at, at += (n))
    QP_TAKE(sgn, w->m); QP_TAKE(bnd, w->m); QP_TAKE(rd, w->nz);
    QP_TAKE(Ct, ng * nx); QP_TAKE(wrow, ng); QP_TAKE(crow, ng);
    QP_TAKE(t, w->m); QP_TAKE(lam, w->m); QP_TAKE(dt, w->m); QP_TAKE(dlam, w->m);
    QP_TAKE(rc, w->m); QP_TAKE(re, w->m); QP_TAKE(W, w->m);
    QP_TAKE(Ht, (N + 1) * w->ns * w->ns); QP_TAKE(q, w->nz); QP_TAKE(zp, w->nz);
    QP_TAKE(P, (N + 1) * nx * nx); QP_TAKE(p, (N + 1) * nx); QP_TAKE(L, N * nu * nu);
    QP_TAKE(K, N * nu * nx); QP_TAKE(kff, N * nu); QP_TAKE(M1, nx * w->ns); QP_TAKE(G, w->ns * w->ns);
    QP_TAKE(v, w->ns); QP_TAKE(Cz, ng); QP_TAKE(Cdz, ng);
#undef QP_TAKE
    w->idx = qp->iwork;
    w->row = qp->iwork + w->m;
}

/* The inequalities present (finite bounds; x_0 is fixed by its equality and has none):
 * lower and upper bounds of z, then lower and upper rows. A row without a finite bound is left
 * out of every product (a caller drops a row by giving it none). */
static void qp_active(const nhmpc_ocpqp *qp, qp_work *w)
{
    int j, c, p = 0, n = 0;
    for (j = QP_NX(qp); j < w->nz; ++j) {
        if (fabs(qp->lb[j]) < QP_INF) { w->idx[n] = j; w->sgn[n] = 1.0; w->bnd[n++] = qp->lb[j]; }
        if (fabs(qp->ub[j]) < QP_INF) { w->idx[n] = j; w->sgn[n] = -1.0; w->bnd[n++] = qp->ub[j]; }
    }
    w->n_box = n;
    for (j = 0; j < QP_NG(qp); ++j) {
        int lo = fabs(qp->lg[j]) < QP_INF, up = fabs(qp->ug[j]) < QP_INF;
        if (!lo && !up) continue;
        if (lo) { w->idx[n] = w->nz + p; w->sgn[n] = 1.0; w->bnd[n++] = qp->lg[j]; }
        if (up) { w->idx[n] = w->nz + p; w->sgn[n] = -1.0; w->bnd[n++] = qp->ug[j]; }
        for (c = 0; c < QP_NX(qp); ++c) w->Ct[p * QP_NX(qp) + c] = qp->C[j + c * QP_NG(qp)];
        w->row[p++] = j;
    }
    w->n_act = n;
    w->n_rows = p;
}

/* D_i z of inequality i (unsigned): z_j, or (C x_N)_p from Cz */
static double qp_dz(const qp_work *w, int i, const double *z, const double *Cz)
{
    int j = w->idx[i];
    return i < w->n_box ? z[j] : Cz[j - w->nz];
}

static void qp_rows(const nhmpc_ocpqp *qp, const qp_work *w, const double *z, double *Cz)
{
    int j, c, nx = QP_NX(qp);
    const double *xN = z + QP_N(qp) * (nx + QP_NU(qp));
    for (j = 0; j < w->n_rows; ++j) {
        const double *row = w->Ct + j * nx;
        double acc = 0.0;
        for (c = 0; c < nx; ++c) acc += row[c] * xN[c];
        Cz[j] = acc;
    }
}

/* stage block and local index of z's entry j */
static void qp_locate(const nhmpc_ocpqp *qp, int j, int *k, int *loc)
{
    int ns = QP_NX(qp) + QP_NU(qp);
    *k = j / ns;
    if (*k > QP_N(qp)) *k = QP_N(qp);
    *loc = j - *k * ns;
}

/* Cholesky L L' of the n x n column-major a (lower triangle used), in place; 0 if not PD. */
static int qp_chol(double *a, int n)
{
    int i, j, k;
    for (j = 0; j < n; ++j) {
        double d = a[j + j * n], d0 = fabs(d);
        for (k = 0; k < j; ++k) d -= a[j + k * n] * a[j + k * n];
        if (!(d > QP_PIVOT_MIN * d0)) return 0; /* relative: the barrier terms can make the diagonal huge */
        d = sqrt(d);
        a[j + j * n] = d;
        for (i = j + 1; i < n; ++i) {
            double v = a[i + j * n];
            for (k = 0; k < j; ++k) v -= a[i + k * n] * a[j + k * n];
            a[i + j * n] = v / d;
        }
    }
    return 1;
}

/* x := (L L')^-1 x for the factor of qp_chol */
static void qp_chol_solve(const double *L, int n, double *x)
{
    int i, k;
    for (i = 0; i < n; ++i) {
        double v = x[i];
        for (k = 0; k < i; ++k) v -= L[i + k * n] * x[k];
        x[i] = v / L[i + i * n];
    }
    for (i = n - 1; i >= 0; --i) {
        double v = x[i];
        for (k = i + 1; k < n; ++k) v -= L[k + i * n] * x[k];
        x[i] = v / L[i + i * n];
    }
}

/* Backward Riccati factorisation of H + D' W D under the dynamics. */
static int qp_factor(const nhmpc_ocpqp *qp, qp_work *w)
{
    int nx = QP_NX(qp), nu = QP_NU(qp), N = QP_N(qp), ng = w->n_rows, ns = w->ns;
    int i, j, k, a, c;
    double *HN = w->Ht + N * ns * ns;
    memcpy(w->Ht, qp->H, sizeof(double) * (size_t)((N + 1) * ns * ns));
    memset(w->wrow, 0, sizeof(double) * (size_t)ng);
    for (i = 0; i < w->n_box; ++i) {
        qp_locate(qp, w->idx[i], &k, &j);
        w->Ht[k * ns * ns + j + j * ns] += w->W[i];
    }
    for (; i < w->n_act; ++i) w->wrow[w->idx[i] - w->nz] += w->W[i]; /* a row's lower and upper bound act together */
    for (j = 0; j < ng; ++j) { /* H_N += C' diag(wrow) C, upper triangle */
        const double *row = w->Ct + j * nx;
        double wr = w->wrow[j];
        if (wr == 0.0) continue;
        for (c = 0; c < nx; ++c) {
            double wc = wr * row[c];
            for (a = 0; a <= c; ++a) HN[a + c * ns] += wc * row[a];
        }
    }
    for (c = 0; c < nx; ++c) /* the rows filled the upper triangle of block N */
        for (a = c + 1; a < nx; ++a) HN[a + c * ns] = HN[c + a * ns];
    /* P_N */
    for (c = 0; c < nx; ++c)
        for (a = 0; a < nx; ++a) w->P[N * nx * nx + a + c * nx] = w->Ht[N * ns * ns + a + c * ns];
    for (k = N - 1; k >= 0; --k) {
        const double *AB = qp->AB + k * nx * ns, *Pn = w->P + (k + 1) * nx * nx;
        double *G = w->G, *L = w->L + k * nu * nu, *K = w->K + k * nu * nx, *Pk = w->P + k * nx * nx;
        /* M1 = P_{k+1} [A B] */
        for (c = 0; c < ns; ++c)
            for (a = 0; a < nx; ++a) {
                double acc = 0.0;
                for (i = 0; i < nx; ++i) acc += Pn[a + i * nx] * AB[i + c * nx];
                w->M1[a + c * nx] = acc;
            }
        /* G = Ht_k + [A B]' M1 */
        for (c = 0; c < ns; ++c)
            for (a = 0; a < ns; ++a) {
                double acc = w->Ht[k * ns * ns + a + c * ns];
                for (i = 0; i < nx; ++i) acc += AB[i + a * nx] * w->M1[i + c * nx];
                G[a + c * ns] = acc;
            }
        for (c = 0; c < nu; ++c)
            for (a = 0; a < nu; ++a) L[a + c * nu] = 0.5 * (G[nx + a + (nx + c) * ns] + G[nx + c + (nx + a) * ns]);
        if (!qp_chol(L, nu)) return 0;
        /* K = Rbar^-1 Sbar, Sbar = G[u, x] */
        for (c = 0; c < nx; ++c) {
            for (a = 0; a < nu; ++a) K[a + c * nu] = G[nx + a + c * ns];
            qp_chol_solve(L, nu, K + c * nu);
        }
        /* P_k = Qbar - Sbar' K, symmetrised */
        for (c = 0; c < nx; ++c)
            for (a = 0; a <= c; ++a) {
                double acc = 0.5 * (G[a + c * ns] + G[c + a * ns]);
                for (j = 0; j < nu; ++j) acc -= G[nx + j + a * ns] * K[j + c * nu];
                Pk[a + c * nx] = acc;
                Pk[c + a * nx] = acc;
            }
    }
    return 1;
}

/* The step dz (in zp) of the factorisation for the gradient q under the homogeneous equalities
 * dx_0 = 0, dx_{k+1} = A_k dx_k + B_k du_k. */
static void qp_riccati_solve(const nhmpc_ocpqp *qp, qp_work *w)
{
    int nx = QP_NX(qp), nu = QP_NU(qp), N = QP_N(qp), ns = w->ns;
    int i, k, a;
    memcpy(w->p + N * nx, w->q + N * ns, sizeof(double) * (size_t)nx);
    for (k = N - 1; k >= 0; --k) {
        const double *AB = qp->AB + k * nx * ns, *pn = w->p + (k + 1) * nx;
        const double *K = w->K + k * nu * nx;
        double *kff = w->kff + k * nu, *pk = w->p + k * nx, *v = w->v;
        for (a = 0; a < ns; ++a) {
            double acc = w->q[k * ns + a];
            for (i = 0; i < nx; ++i) acc += AB[i + a * nx] * pn[i];
            v[a] = acc;
        }
        for (a = 0; a < nu; ++a) kff[a] = v[nx + a];
        qp_chol_solve(w->L + k * nu * nu, nu, kff);
        /* p_k = qbar - K' rbar */
        for (a = 0; a < nx; ++a) {
            double acc = v[a];
            for (i = 0; i < nu; ++i) acc -= K[i + a * nu] * v[nx + i];
            pk[a] = acc;
        }
    }
    memset(w->zp, 0, sizeof(double) * (size_t)nx);
    for (k = 0; k < N; ++k) {
        const double *AB = qp->AB + k * nx * ns, *K = w->K + k * nu * nx;
        double *xk = w->zp + k * ns, *uk = xk + nx, *xn = xk + ns;
        for (a = 0; a < nu; ++a) {
            double acc = w->kff[k * nu + a];
            for (i = 0; i < nx; ++i) acc += K[a + i * nu] * xk[i];
            uk[a] = -acc;
        }
        for (a = 0; a < nx; ++a) {
            double acc = 0.0;
            for (i = 0; i < ns; ++i) acc += AB[a + i * nx] * xk[i];
            xn[a] = acc;
        }
    }
}

/* The Newton step: the Riccati solve for the gradient q = r_d + sum_i s_i D_i' (rc_i + lam_i re_i) / t_i,
 * then the slack and multiplier steps. */
static void qp_newton(const nhmpc_ocpqp *qp, qp_work *w)
{
    int i, c, ng = w->n_rows, nx = QP_NX(qp), xN = QP_N(qp) * w->ns;
    memcpy(w->q, w->rd, sizeof(double) * (size_t)w->nz);
    memset(w->crow, 0, sizeof(double) * (size_t)ng);
    for (i = 0; i < w->n_box; ++i) w->q[w->idx[i]] += w->sgn[i] * (w->rc[i] + w->lam[i] * w->re[i]) / w->t[i];
    for (; i < w->n_act; ++i) w->crow[w->idx[i] - w->nz] += w->sgn[i] * (w->rc[i] + w->lam[i] * w->re[i]) / w->t[i];
    for (i = 0; i < ng; ++i) {
        const double *row = w->Ct + i * nx;
        double cr = w->crow[i];
        if (cr == 0.0) continue;
        for (c = 0; c < nx; ++c) w->q[xN + c] += row[c] * cr;
    }
    qp_riccati_solve(qp, w);
    qp_rows(qp, w, w->zp, w->Cdz);
    for (i = 0; i < w->n_act; ++i) {
        w->dt[i] = w->sgn[i] * qp_dz(w, i, w->zp, w->Cdz) + w->re[i];
        w->dlam[i] = -(w->rc[i] + w->lam[i] * w->dt[i]) / w->t[i];
    }
}

/* The multipliers at the current iterate: lam_z and lam_g from the slack multipliers, then those
 * of the equalities from stationarity in x_N, ..., x_0 (backwards):
 * lam_k = (H z)_{x_k} + g_{x_k} + lam_z(x_k) + A_k' lam_{k+1} (+ C' lam_g at N), negated at k = 0.
 * The stationarity residual left is in the inputs, (H z + g + lam_z)_{u_k} + B_k' lam_{k+1}: into
 * w->rd (zero for the states); returns its largest magnitude. */
static double qp_multipliers(const nhmpc_ocpqp *qp, qp_work *w)
{
    int nx = QP_NX(qp), ng = w->n_rows, N = QP_N(qp), ns = w->ns, k, a, i;
    double res = 0.0, *lam_row = w->crow; /* the present rows' multipliers (crow is free here) */
    memset(qp->lam_z, 0, sizeof(double) * (size_t)w->nz);
    memset(lam_row, 0, sizeof(double) * (size_t)ng);
    for (i = 0; i < w->n_box; ++i) qp->lam_z[w->idx[i]] -= w->sgn[i] * w->lam[i];
    for (; i < w->n_act; ++i) lam_row[w->idx[i] - w->nz] -= w->sgn[i] * w->lam[i];
    for (i = 0; i < QP_NG(qp); ++i) qp->lam_g[i] = 0.0;
    for (i = 0; i < ng; ++i) qp->lam_g[w->row[i]] = lam_row[i];
    for (k = N; k >= 0; --k) {
        const double *Hk = qp->H + k * ns * ns, *zk = qp->z + k * ns;
        int n = k < N ? ns : nx;
        double *lk = qp->lam_eq + k * nx;
        for (a = 0; a < n; ++a) {
            double acc = qp->g[k * ns + a] + qp->lam_z[k * ns + a];
            for (i = 0; i < n; ++i) acc += Hk[a + i * ns] * zk[i];
            if (k < N)
                for (i = 0; i < nx; ++i) acc += qp->AB[k * nx * ns + i + a * nx] * qp->lam_eq[(k + 1) * nx + i];
            else
                for (i = 0; i < ng; ++i) acc += w->Ct[i * nx + a] * lam_row[i];
            if (a < nx) lk[a] = k == 0 ? -acc : acc;
            else res = fabs(acc) > res ? fabs(acc) : res;
            w->rd[k * ns + a] = a < nx ? 0.0 : acc;
        }
    }
    return res;
}

static double qp_max_step(const qp_work *w)
{
    int i;
    double alpha = 1.0;
    for (i = 0; i < w->n_act; ++i) {
        if (w->dt[i] < 0.0 && -w->t[i] / w->dt[i] < alpha) alpha = -w->t[i] / w->dt[i];
        if (w->dlam[i] < 0.0 && -w->lam[i] / w->dlam[i] < alpha) alpha = -w->lam[i] / w->dlam[i];
    }
    return alpha;
}

QP_API int QP_FN(_ocpqp_solve)(nhmpc_ocpqp *qp, int max_iter, double tol)
{
    qp_work w;
    int i, it, na, nx = QP_NX(qp), ns = QP_NX(qp) + QP_NU(qp), k, a;
    double r0 = 0.0;
    qp_layout(qp, &w);
    qp_active(qp, &w);
    na = w.n_act;
    /* start: the trajectory of u = 0 (it satisfies the equalities, and every Newton step keeps
     * them), slacks at least 1, multipliers 1 */
    memset(qp->z, 0, sizeof(double) * (size_t)w.nz);
    memcpy(qp->z, qp->x0, sizeof(double) * (size_t)nx);
    for (k = 0; k < QP_N(qp); ++k)
        for (a = 0; a < nx; ++a) {
            double acc = qp->b[k * nx + a];
            for (i = 0; i < nx; ++i) acc += qp->AB[k * nx * ns + a + i * nx] * qp->z[k * ns + i];
            qp->z[(k + 1) * ns + a] = acc;
        }
    qp_rows(qp, &w, qp->z, w.Cz);
    for (i = 0; i < na; ++i) {
        w.t[i] = w.sgn[i] * (qp_dz(&w, i, qp->z, w.Cz) - w.bnd[i]);
        if (w.t[i] < 1.0) w.t[i] = 1.0;
        w.lam[i] = 1.0;
    }
    for (i = 0; i < w.nz; ++i) r0 = fabs(qp->g[i]) > r0 ? fabs(qp->g[i]) : r0;
    r0 = r0 > 1.0 ? r0 : 1.0;
    for (it = 0; it < max_iter; ++it) {
        double mu = 0.0, mu_aff = 0.0, alpha, sigma, re_max = 0.0, res_d;
        qp->iterations = it;
        qp_rows(qp, &w, qp->z, w.Cz);
        for (i = 0; i < na; ++i) {
            w.re[i] = w.sgn[i] * (qp_dz(&w, i, qp->z, w.Cz) - w.bnd[i]) - w.t[i];
            re_max = fabs(w.re[i]) > re_max ? fabs(w.re[i]) : re_max;
            w.W[i] = w.lam[i] / w.t[i];
            mu += w.t[i] * w.lam[i];
        }
        mu = na > 0 ? mu / na : 0.0;
        if (!(mu == mu) || !(re_max == re_max)) return NHMPC_QP_NUMERIC;
        res_d = qp_multipliers(qp, &w);
        if (mu <= tol && re_max <= tol && res_d <= tol * r0) break;
        if (!qp_factor(qp, &w)) return NHMPC_QP_NOT_CONVEX;
        /* predictor */
        for (i = 0; i < na; ++i) w.rc[i] = w.t[i] * w.lam[i];
        qp_newton(qp, &w);
        alpha = qp_max_step(&w);
        for (i = 0; i < na; ++i) mu_aff += (w.t[i] + alpha * w.dt[i]) * (w.lam[i] + alpha * w.dlam[i]);
        mu_aff = na > 0 ? mu_aff / na : 0.0;
        sigma = mu > 0.0 ? mu_aff / mu : 0.0;
        sigma = sigma * sigma * sigma;
        /* corrector */
        for (i = 0; i < na; ++i) w.rc[i] = w.t[i] * w.lam[i] + w.dt[i] * w.dlam[i] - sigma * mu;
        qp_newton(qp, &w);
        alpha = QP_STEP_TAU * qp_max_step(&w);
        if (alpha > 1.0) alpha = 1.0;
        for (i = 0; i < w.nz; ++i) qp->z[i] += alpha * w.zp[i];
        for (i = 0; i < na; ++i) {
            w.t[i] += alpha * w.dt[i];
            w.lam[i] += alpha * w.dlam[i];
        }
        qp->iterations = it + 1;
    }
    if (it == max_iter) qp_multipliers(qp, &w);
    for (i = 0; i < w.nz; ++i)
        if (!(qp->z[i] == qp->z[i]) || fabs(qp->z[i]) > 1e300) return NHMPC_QP_NUMERIC;
    return it < max_iter ? NHMPC_QP_OK : NHMPC_QP_MAX_ITER;
}
