/* nhcodegen runtime: status table, timing and small numeric helpers. */
#define _POSIX_C_SOURCE 199309L
#include "nhmpc_runtime.h"

#include <math.h>
#include <string.h>
/* ---- platform: the only clock of the runtime --------------------------------------
 * POSIX clock_gettime by default. A target without it (bare-metal newlib) defines
 * NHMPC_WALL_CLOCK to an expression of type double in seconds, e.g.
 * -DNHMPC_WALL_CLOCK=board_seconds() (declared in a header passed with -include), or to 0.0
 * (then max_wall_time never fires and solve_time reads 0). */
#ifndef NHMPC_WALL_CLOCK
#include <time.h>
#endif

int nhmpc_status_from_ipopt(int ipopt_status)
{
    switch (ipopt_status) {
    case 0: return NHMPC_OK;                 /* Solve_Succeeded */
    case 1: return NHMPC_OK_ACCEPTABLE;      /* Solved_To_Acceptable_Level */
    case 2: return NHMPC_INFEASIBLE;         /* Infeasible_Problem_Detected */
    case 3: return NHMPC_SOLVER_FAILED;      /* Search_Direction_Becomes_Too_Small */
    case 4: return NHMPC_SOLVER_FAILED;      /* Diverging_Iterates */
    case 5: return NHMPC_SOLVER_FAILED;      /* User_Requested_Stop */
    case 6: return NHMPC_SOLVER_FAILED;      /* Feasible_Point_Found (square problems only) */
    case -1: return NHMPC_MAX_ITER;          /* Maximum_Iterations_Exceeded */
    case -2: return NHMPC_SOLVER_FAILED;     /* Restoration_Failed */
    case -3: return NHMPC_SOLVER_FAILED;     /* Error_In_Step_Computation */
    case -4: return NHMPC_MAX_CPU_TIME;      /* Maximum_CpuTime_Exceeded */
    case -5: return NHMPC_MAX_CPU_TIME;      /* Maximum_WallTime_Exceeded (3.14) */
    case -10: return NHMPC_INTERNAL_ERROR;   /* Not_Enough_Degrees_Of_Freedom */
    case -11: return NHMPC_INTERNAL_ERROR;   /* Invalid_Problem_Definition */
    case -12: return NHMPC_INVALID_OPTION;   /* Invalid_Option */
    case -13: return NHMPC_NUMERIC_ERROR;    /* Invalid_Number_Detected */
    case -100: return NHMPC_INTERNAL_ERROR;  /* Unrecoverable_Exception */
    case -101: return NHMPC_INTERNAL_ERROR;  /* NonIpopt_Exception_Thrown */
    case -102: return NHMPC_INTERNAL_ERROR;  /* Insufficient_Memory */
    case -199: return NHMPC_INTERNAL_ERROR;  /* Internal_Error */
    default: return NHMPC_INTERNAL_ERROR;
    }
}

const char *nhmpc_status_name(int status)
{
    switch (status) {
    case NHMPC_OK: return "ok";
    case NHMPC_OK_ACCEPTABLE: return "ok_acceptable";
    case NHMPC_INFEASIBLE: return "infeasible";
    case NHMPC_MAX_ITER: return "max_iter";
    case NHMPC_MAX_CPU_TIME: return "max_cpu_time";
    case NHMPC_SOLVER_FAILED: return "solver_failed";
    case NHMPC_NUMERIC_ERROR: return "numeric_error";
    case NHMPC_INTERNAL_ERROR: return "internal_error";
    case NHMPC_INVALID_X0: return "invalid_x0";
    case NHMPC_X0_OUT_OF_BOUNDS: return "x0_out_of_bounds";
    case NHMPC_NULL_ARGUMENT: return "null_argument";
    case NHMPC_INVALID_OPTION: return "invalid_option";
    case NHMPC_NO_SOLUTION: return "no_solution";
    case NHMPC_OUT_OF_MEMORY: return "out_of_memory";
    case NHMPC_INVALID_PARAMETER: return "invalid_parameter";
    default: return "unknown";
    }
}

double nhmpc_wall_time(void)
{
#ifdef NHMPC_WALL_CLOCK
    return NHMPC_WALL_CLOCK;
#else
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
#endif
}

double nhmpc_clip(double v, double lo, double hi)
{
    if (v != v) { /* NaN */
        if (lo > 0.0) return lo;
        if (hi < 0.0) return hi;
        return 0.0;
    }
    return v < lo ? lo : (v > hi ? hi : v);
}

int nhmpc_all_finite(const double *v, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) return 0;
    }
    return 1;
}

/* work layout: for each hidden layer l (1..L-1) its activations h_l (dims[l]) and
 * pre-activation tangents Z_l (dims[l] x n_in, column-major); then two buffers of the
 * widest layer. Weights are column-major, so every product is an axpy over contiguous
 * memory (vectorised, and each sum keeps its order). */
static int nhmpc_mlp_widest(const nhmpc_mlp *m)
{
    int l, w = 0;
    for (l = 0; l <= m->n_layers; ++l) w = m->dims[l] > w ? m->dims[l] : w;
    return w;
}

/* h_l of hidden layer l; Z_l follows it */
static double *nhmpc_mlp_layer(const nhmpc_mlp *m, double *work, int l)
{
    int k;
    for (k = 1; k < l; ++k) work += m->dims[k] * (1 + m->dims[0]);
    return work;
}

int nhmpc_mlp_work_size(const nhmpc_mlp *m)
{
    int l, n = 2 * nhmpc_mlp_widest(m);
    for (l = 1; l < m->n_layers; ++l) n += m->dims[l] * (1 + m->dims[0]);
    return n;
}

static void nhmpc_axpy(int n, double a, const double *restrict x, double *restrict y)
{
    int i;
    for (i = 0; i < n; ++i) y[i] += a * x[i];
}

/* The coefficient of column k of a layer's product: x[k], or (1 - d[k]^2) x[k] for a tangent
 * (d: the previous layer's activations; tanh' = 1 - tanh^2). */
#define NHMPC_MLP_COEF(x, d, k) ((d) != NULL ? (1.0 - (d)[k] * (d)[k]) * (x)[k] : (x)[k])
#define NHMPC_MLP_BLOCK 16 /* most rows per block: their sums stay in registers across the columns of W */

/* Rows i0 .. i0 + nb - 1 of y1 += W c1 and y2 += W c2 (y2 NULL: y1 only); nb a constant where it
 * is inlined, so the compiler keeps the sums in registers. */
static void nhmpc_mlp_rows(int nb, int i0, int n, int n_prev, const double *restrict W, const double *x1,
                           const double *d1, double *restrict y1, const double *x2, const double *d2, double *restrict y2)
{
    double s1[NHMPC_MLP_BLOCK], s2[NHMPC_MLP_BLOCK];
    int k, r;
    for (r = 0; r < nb; ++r) s1[r] = y1[i0 + r];
    if (y2 != NULL) {
        for (r = 0; r < nb; ++r) s2[r] = y2[i0 + r];
        for (k = 0; k < n_prev; ++k) {
            const double *Wk = W + k * n + i0, a1 = NHMPC_MLP_COEF(x1, d1, k), a2 = NHMPC_MLP_COEF(x2, d2, k);
            for (r = 0; r < nb; ++r) {
                s1[r] += a1 * Wk[r];
                s2[r] += a2 * Wk[r];
            }
        }
        for (r = 0; r < nb; ++r) y2[i0 + r] = s2[r];
    } else {
        for (k = 0; k < n_prev; ++k) {
            const double *Wk = W + k * n + i0, a1 = NHMPC_MLP_COEF(x1, d1, k);
            for (r = 0; r < nb; ++r) s1[r] += a1 * Wk[r];
        }
    }
    for (r = 0; r < nb; ++r) y1[i0 + r] = s1[r];
}

/* y1 += W c1 and y2 += W c2 (W n x n_prev, column-major; c from NHMPC_MLP_COEF), by blocks of
 * 16, 8, 4 and 1 rows: each y[i] still adds its n_prev terms in the order of k, as n_prev axpys
 * would (the same bits), with W read once for both outputs and the sums kept out of memory. */
static void nhmpc_mlp_product(int n, int n_prev, const double *restrict W, const double *x1, const double *d1,
                              double *restrict y1, const double *x2, const double *d2, double *restrict y2)
{
    int i0 = 0;
    for (; i0 + 16 <= n; i0 += 16) nhmpc_mlp_rows(16, i0, n, n_prev, W, x1, d1, y1, x2, d2, y2);
    for (; i0 + 8 <= n; i0 += 8) nhmpc_mlp_rows(8, i0, n, n_prev, W, x1, d1, y1, x2, d2, y2);
    for (; i0 + 4 <= n; i0 += 4) nhmpc_mlp_rows(4, i0, n, n_prev, W, x1, d1, y1, x2, d2, y2);
    for (; i0 < n; ++i0) nhmpc_mlp_rows(1, i0, n, n_prev, W, x1, d1, y1, x2, d2, y2);
}

static double nhmpc_dot(int n, const double *restrict x, const double *restrict y)
{
    int i;
    double s = 0.0;
    for (i = 0; i < n; ++i) s += x[i] * y[i];
    return s;
}

/* out[k] = W[:, k]' x for the m columns of W (n x m, column-major), four at a time: x[i] is read
 * once for four independent sums (nhmpc_dot's one sum waits on each addition), each still in the
 * order of i (the same bits). */
static void nhmpc_dots(int n, int m, const double *restrict W, const double *restrict x, double *restrict out)
{
    int k = 0, i;
    for (; k + 4 <= m; k += 4) {
        const double *w0 = W + k * n, *w1 = w0 + n, *w2 = w1 + n, *w3 = w2 + n;
        double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
        for (i = 0; i < n; ++i) {
            const double xi = x[i];
            s0 += w0[i] * xi;
            s1 += w1[i] * xi;
            s2 += w2[i] * xi;
            s3 += w3[i] * xi;
        }
        out[k] = s0;
        out[k + 1] = s1;
        out[k + 2] = s2;
        out[k + 3] = s3;
    }
    for (; k < m; ++k) out[k] = nhmpc_dot(n, W + k * n, x);
}

void nhmpc_mlp_eval(const nhmpc_mlp *m, const double *x, double *y, double *J, double *work)
{
    const int n_in = m->dims[0], L = m->n_layers;
    double *u = nhmpc_mlp_layer(m, work, L); /* standardised input, then the output layer's z */
    double *z_out = u + nhmpc_mlp_widest(m);
    const double *h_prev = u, *Z_prev = NULL;
    double *next = work;
    int l, i, k, j;
    for (k = 0; k < n_in; ++k) u[k] = (x[k] - m->in_mean[k]) / m->in_std[k];
    for (l = 1; l <= L; ++l) {
        const int n = m->dims[l], n_prev = m->dims[l - 1];
        const double *W = m->W[l - 1];
        double *z = l < L ? next : z_out, *Z = l < L ? next + n : J;
        memcpy(z, m->b[l - 1], sizeof(double) * (size_t)n);
        if (J == NULL) { /* the value only: the same bits as with J */
            nhmpc_mlp_product(n, n_prev, W, h_prev, NULL, z, NULL, NULL, NULL);
        } else if (l == 1) {
            for (i = 0; i < n * n_in; ++i) Z[i] = 0.0;
            nhmpc_mlp_product(n, n_prev, W, h_prev, NULL, z, NULL, NULL, NULL);
            for (j = 0; j < n_in; ++j) nhmpc_axpy(n, 1.0 / m->in_std[j], W + j * n, Z + j * n);
        } else {
            /* z = b + W h and the tangents Z_j = W diag(1 - h^2) Z_prev_j, two at a time */
            for (i = 0; i < n * n_in; ++i) Z[i] = 0.0;
            nhmpc_mlp_product(n, n_prev, W, h_prev, NULL, z, Z_prev, h_prev, Z);
            for (j = 1; j < n_in; j += 2)
                nhmpc_mlp_product(n, n_prev, W, Z_prev + j * n_prev, h_prev, Z + j * n, Z_prev + (j + 1) * n_prev, h_prev,
                                  j + 1 < n_in ? Z + (j + 1) * n : NULL);
        }
        if (l < L) {
            for (i = 0; i < n; ++i) z[i] = tanh(z[i]); /* h_l over z_l */
            h_prev = z;
            Z_prev = Z;
            next = Z + n * n_in;
        }
    }
    for (i = 0; i < m->dims[L]; ++i) {
        y[i] = m->out_mean[i] + m->out_std[i] * z_out[i];
        if (J != NULL)
            for (j = 0; j < n_in; ++j) J[i + j * m->dims[L]] *= m->out_std[i];
    }
}

void nhmpc_mlp_curvature(const nhmpc_mlp *m, const double *c, double *H, double *work)
{
    const int n_in = m->dims[0], L = m->n_layers, widest = nhmpc_mlp_widest(m);
    double *adj = nhmpc_mlp_layer(m, work, L), *scaled = adj + widest;
    int l, i, k, j;
    for (j = 0; j < n_in * n_in; ++j) H[j] = 0.0;
    /* adjoint of h_{L-1}: W_L^T (out_std .* c) */
    for (i = 0; i < m->dims[L]; ++i) scaled[i] = m->out_std[i] * c[i];
    nhmpc_dots(m->dims[L], m->dims[L - 1], m->W[L - 1], scaled, adj);
    for (l = L - 1; l >= 1; --l) {
        const int n = m->dims[l];
        const double *h = nhmpc_mlp_layer(m, work, l), *Z = h + n;
        for (i = 0; i < n; ++i) {
            const double d = 1.0 - h[i] * h[i];
            scaled[i] = adj[i] * d;            /* adjoint of z_l */
            adj[i] = -2.0 * adj[i] * h[i] * d; /* adj * tanh''(z): the layer's weight in H */
        }
        /* H += Z' diag(adj) Z, its upper triangle (H's lower one mirrors it at the end), each
         * entry summed in a register in the order of i */
        for (j = 0; j < n_in; ++j)
            for (k = 0; k <= j; ++k) {
                const double *Zj = Z + j * n, *Zk = Z + k * n;
                double acc = H[k + j * n_in];
                for (i = 0; i < n; ++i) acc += adj[i] * Zj[i] * Zk[i];
                H[k + j * n_in] = acc;
            }
        if (l > 1) nhmpc_dots(n, m->dims[l - 1], m->W[l - 1], scaled, adj);
    }
    for (j = 0; j < n_in; ++j)
        for (k = j + 1; k < n_in; ++k) H[k + j * n_in] = H[j + k * n_in];
}
