/* nhcodegen runtime: sparse LDL^T for IPOPT's KKT systems behind MA27's interface
 * (see nhmpc_kkt.h for why and how). */
#include "nhmpc_kkt.h"

#include <limits.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Pivots smaller than this fraction of the terms that formed them are cancellation noise. */
#define KKT_PIVOT_REL 1e-14
/* Above this order the bit-matrix minimum degree (n^2/8 bytes) is not used: natural order. */
#define KKT_MIN_DEGREE_MAX_N 4096
#define KKT_HEADER 4 /* iw[0] = n, iw[1] = nnz(L), iw[2] = nz, iw[3] = 1 once factorised */

/* MA27's INFO and IFLAG codes that IPOPT reads */
#define MA27_OUT_OF_RANGE 1
#define MA27_SINGULAR (-5)
#define MA27_LIW_SMALL (-3)
#define MA27_LA_SMALL (-4)
#define MA27_FAILED (-1)

static struct {
    int n_x, n_c, n_d, set;
} kkt_classes;

static struct {
    const int *perm;
    int n;
} kkt_order;

void nhmpc_kkt_set_order(const int *perm, int n)
{
    kkt_order.perm = n > 0 ? perm : NULL;
    kkt_order.n = kkt_order.perm != NULL ? n : 0;
}

/* The given order if it fits this matrix (and is a permutation); `seen` is n bytes. */
static int take_given_order(int n, int *P, unsigned char *seen)
{
    int k;
    if (kkt_order.perm == NULL || kkt_order.n != n) return 0;
    memset(seen, 0, (size_t)n);
    for (k = 0; k < n; ++k) {
        int r = kkt_order.perm[k];
        if (r < 0 || r >= n || seen[r]) return 0;
        seen[r] = 1;
        P[k] = r;
    }
    return 1;
}

void nhmpc_kkt_set_classes(int n_x, int n_c, int n_d)
{
    kkt_classes.n_x = n_x;
    kkt_classes.n_c = n_c;
    kkt_classes.n_d = n_d;
    kkt_classes.set = n_x >= 0 && n_c >= 0 && n_d >= 0;
}

static int popcount64(uint64_t x)
{
#if defined(__GNUC__) || defined(__clang__)
    return __builtin_popcountll(x);
#else
    int c = 0;
    for (; x != 0; x &= x - 1) ++c;
    return c;
#endif
}

static int lowest_bit(uint64_t x)
{
#if defined(__GNUC__) || defined(__clang__)
    return __builtin_ctzll(x);
#else
    int b = 0;
    while (!(x & 1u)) {
        x >>= 1;
        ++b;
    }
    return b;
#endif
}

/* Both triangles of the pattern as CSC (duplicates kept; diagonal entries once each);
 * `map` (2 nz, may be NULL) records where each triplet's values go (-1 = dropped). */
static int csc_from_triplets(int n, int nz, const int *irn, const int *icn, int *Ap, int *Ai, int *next, int *map)
{
    int k, j, out_of_range = 0;
    memset(Ap, 0, sizeof(int) * (size_t)(n + 1));
    for (k = 0; k < nz; ++k) {
        int r = irn[k] - 1, c = icn[k] - 1;
        if (r < 0 || r >= n || c < 0 || c >= n) {
            out_of_range = 1;
            continue;
        }
        Ap[c + 1]++;
        if (r != c) Ap[r + 1]++;
    }
    for (j = 0; j < n; ++j) {
        Ap[j + 1] += Ap[j];
        next[j] = Ap[j];
    }
    for (k = 0; k < nz; ++k) {
        int r = irn[k] - 1, c = icn[k] - 1;
        if (map != NULL) map[2 * k] = map[2 * k + 1] = -1;
        if (r < 0 || r >= n || c < 0 || c >= n) continue;
        if (map != NULL) map[2 * k] = next[c];
        Ai[next[c]++] = r;
        if (r != c) {
            if (map != NULL) map[2 * k + 1] = next[r];
            Ai[next[r]++] = c;
        }
    }
    return out_of_range;
}

/* Minimum degree on the elimination graph, exact degrees from bit rows. A row is a
 * candidate once it is primal (x, s) or has been filled by an eliminated neighbour. */
static int order_min_degree(int n, const int *Ap, const int *Ai, const unsigned char *candidate_at_start, int *perm)
{
    size_t words = ((size_t)n + 63) / 64;
    uint64_t *adj = (uint64_t *)calloc((size_t)n * words, sizeof(uint64_t));
    uint64_t *row = (uint64_t *)malloc(words * sizeof(uint64_t));
    int *deg = (int *)malloc(sizeof(int) * (size_t)n);
    unsigned char *state = (unsigned char *)malloc((size_t)n); /* bit 0 candidate, bit 1 eliminated */
    int i, p, step;
    if (adj == NULL || row == NULL || deg == NULL || state == NULL) {
        free(adj);
        free(row);
        free(deg);
        free(state);
        return 0;
    }
    for (i = 0; i < n; ++i) {
        for (p = Ap[i]; p < Ap[i + 1]; ++p)
            if (Ai[p] != i) adj[(size_t)i * words + (size_t)Ai[p] / 64] |= (uint64_t)1 << (Ai[p] % 64);
        deg[i] = 0;
        for (p = 0; p < (int)words; ++p) deg[i] += popcount64(adj[(size_t)i * words + (size_t)p]);
        state[i] = candidate_at_start[i] ? 1 : 0;
    }
    for (step = 0; step < n; ++step) {
        int best = -1, best_any = -1;
        size_t w;
        for (i = 0; i < n; ++i) {
            if (state[i] & 2) continue;
            if ((state[i] & 1) && (best < 0 || deg[i] < deg[best])) best = i;
            if (best_any < 0 || deg[i] < deg[best_any]) best_any = i;
        }
        if (best < 0) best = best_any; /* only unfilled multipliers remain: singular anyway */
        perm[step] = best;
        state[best] |= 2;
        memcpy(row, adj + (size_t)best * words, words * sizeof(uint64_t));
        for (w = 0; w < words; ++w) {
            uint64_t bits = row[w];
            while (bits != 0) {
                int j = (int)(w * 64) + lowest_bit(bits);
                uint64_t *aj = adj + (size_t)j * words;
                size_t v;
                bits &= bits - 1;
                deg[j] = 0;
                for (v = 0; v < words; ++v) {
                    aj[v] |= row[v];
                    if (v == (size_t)j / 64) aj[v] &= ~((uint64_t)1 << (j % 64));
                    if (v == (size_t)best / 64) aj[v] &= ~((uint64_t)1 << (best % 64));
                    deg[j] += popcount64(aj[v]);
                }
                state[j] |= 1;
            }
        }
    }
    free(adj);
    free(row);
    free(deg);
    free(state);
    return 1;
}

/* Elimination tree and column counts of L for P A P' (LDL's symbolic step). */
static long long symbolic(int n, const int *Ap, const int *Ai, const int *P, const int *Pinv, int *Parent, int *Lnz,
                     int *Flag)
{
    int k, p;
    long long total = 0;
    for (k = 0; k < n; ++k) {
        int kk = P[k];
        Parent[k] = -1;
        Flag[k] = k;
        Lnz[k] = 0;
        for (p = Ap[kk]; p < Ap[kk + 1]; ++p) {
            int i = Pinv[Ai[p]];
            for (; i < k && Flag[i] != k; i = Parent[i]) {
                if (Parent[i] == -1) Parent[i] = k;
                Lnz[i]++;
                Flag[i] = k;
            }
        }
    }
    for (k = 0; k < n; ++k) total += Lnz[k];
    return total;
}

/* Workspace sizes of the factorisation, from n, nz and nnz(L). */
static long long needed_liw(long long n, long long nz, long long lnz) { return KKT_HEADER + n + (n + 1) + lnz + (n + 1) + 2 * nz + 2 * nz + 4 * n; }
static long long needed_la(long long n, long long nz, long long lnz) { return nz + 2 * nz + lnz + 2 * n; }

/* Common start of MA27AD/BD: clear INFO, reject negative sizes (MA27's IFLAG -1/-2). */
static int sizes_valid(int n, int nz, int *info)
{
    memset(info, 0, sizeof(int) * 20);
    if (n >= 0 && nz >= 0) return 1;
    info[0] = MA27_FAILED;
    return 0;
}

void nhmpc_kkt_ma27id(int *icntl, double *cntl)
{
    int i;
    for (i = 0; i < 30; ++i) icntl[i] = 0;
    for (i = 0; i < 5; ++i) cntl[i] = 0.0;
    cntl[0] = 0.1; /* MA27's default pivot threshold; unused: the order is static, nothing is pivoted */
}

void nhmpc_kkt_ma27ad(int *n_, int *nz_, const int *irn, const int *icn, int *iw, int *liw, int *ikeep, int *iw1,
                      int *nsteps, int *iflag, int *icntl, double *cntl, int *info, double *ops)
{
    int n = *n_, nz = *nz_, i, ok = 1, out_of_range;
    int *Ap = NULL, *Ai = NULL, *next = NULL, *Pinv = NULL;
    unsigned char *candidate = NULL;
    long long lnz = 0, la, liw_needed;
    (void)iw, (void)liw, (void)iw1, (void)iflag, (void)icntl, (void)cntl; /* MA27's own workspaces and controls */
    *ops = 0.0;
    *nsteps = n > 0 ? n : 1; /* IPOPT sizes MA27CD's IW1 by NSTEPS: the solve's workspace */
    if (!sizes_valid(n, nz, info)) return;
    Ap = (int *)malloc(sizeof(int) * (size_t)(n + 1));
    Ai = (int *)malloc(sizeof(int) * (size_t)(2 * (size_t)nz + 1));
    next = (int *)malloc(sizeof(int) * (size_t)(n + 1));
    Pinv = (int *)malloc(sizeof(int) * (size_t)(n + 1));
    candidate = (unsigned char *)malloc((size_t)n + 1);
    if (Ap == NULL || Ai == NULL || next == NULL || Pinv == NULL || candidate == NULL) ok = 0;
    if (ok) {
        int *P = ikeep, *Parent = ikeep + n, *Lnz = ikeep + 2 * n;
        int hinted = kkt_classes.set && kkt_classes.n_x + 2 * kkt_classes.n_d + kkt_classes.n_c == n;
        out_of_range = csc_from_triplets(n, nz, irn, icn, Ap, Ai, next, NULL);
        if (!take_given_order(n, P, candidate)) {
            for (i = 0; i < n; ++i)
                candidate[i] = (unsigned char)(!hinted || i < kkt_classes.n_x + kkt_classes.n_d);
            if (n > KKT_MIN_DEGREE_MAX_N || !order_min_degree(n, Ap, Ai, candidate, P))
                for (i = 0; i < n; ++i) P[i] = i;
        }
        for (i = 0; i < n; ++i) Pinv[P[i]] = i;
        lnz = symbolic(n, Ap, Ai, P, Pinv, Parent, Lnz, next);
        if (out_of_range) info[0] = MA27_OUT_OF_RANGE;
    }
    free(Ap);
    free(Ai);
    free(next);
    free(Pinv);
    free(candidate);
    if (!ok) {
        info[0] = MA27_FAILED;
        return;
    }
    la = needed_la(n, nz, lnz);
    liw_needed = needed_liw(n, nz, lnz);
    if (la > INT_MAX || liw_needed > INT_MAX) {
        info[0] = MA27_FAILED;
        return;
    }
    info[4] = (int)la;         /* NRLNEC */
    info[5] = (int)liw_needed; /* NIRNEC */
    *ops = (double)lnz;
}

void nhmpc_kkt_ma27bd(int *n_, int *nz_, const int *irn, const int *icn, double *a, int *la, int *iw, int *liw,
                      int *ikeep, int *nsteps, int *maxfrt, int *iw1, int *icntl, double *cntl, int *info)
{
    int n = *n_, nz = *nz_, i, k, p, negative = 0;
    long long lnz = 0, need_iw, need_a;
    int *P, *Lp, *Li, *Ap, *Ai, *map, *Pinv, *Flag, *Pattern, *Lrun;
    const int *Parent = ikeep + n, *Lnz = ikeep + 2 * n;
    double *Ax, *Lx, *D, *Y;
    (void)nsteps, (void)iw1, (void)icntl, (void)cntl;
    *maxfrt = n > 0 ? n : 1; /* IPOPT sizes MA27CD's W by MAXFRT: the solve's workspace */
    if (!sizes_valid(n, nz, info)) return;
    for (k = 0; k < n; ++k) lnz += Lnz[k];
    need_iw = needed_liw(n, nz, lnz);
    need_a = needed_la(n, nz, lnz);
    if (*liw < need_iw) {
        info[0] = MA27_LIW_SMALL;
        info[1] = (int)need_iw;
        return;
    }
    if (*la < need_a) {
        info[0] = MA27_LA_SMALL;
        info[1] = (int)need_a;
        return;
    }
    iw[0] = n;
    iw[1] = (int)lnz;
    iw[2] = nz;
    iw[3] = 0;
    P = iw + KKT_HEADER;
    Lp = P + n;
    Li = Lp + n + 1;
    Ap = Li + lnz;
    Ai = Ap + n + 1;
    map = Ai + 2 * nz;
    Pinv = map + 2 * nz;
    Flag = Pinv + n;
    Pattern = Flag + n;
    Lrun = Pattern + n;
    Ax = a + nz;
    Lx = Ax + 2 * nz;
    D = Lx + lnz;
    Y = D + n;

    memcpy(P, ikeep, sizeof(int) * (size_t)n);
    for (k = 0; k < n; ++k) Pinv[P[k]] = k;
    Lp[0] = 0;
    for (k = 0; k < n; ++k) Lp[k + 1] = Lp[k] + Lnz[k];
    (void)csc_from_triplets(n, nz, irn, icn, Ap, Ai, Lrun, map);
    for (p = 0; p < 2 * nz; ++p) {
        if (map[p] >= 0) Ax[map[p]] = a[p / 2];
    }

    /* up-looking LDL': row k of L from a sparse triangular solve along the etree */
    for (k = 0; k < n; ++k) {
        int kk = P[k], top = n;
        double dk, scale;
        Y[k] = 0.0;
        Flag[k] = k;
        Lrun[k] = 0;
        for (p = Ap[kk]; p < Ap[kk + 1]; ++p) {
            int len = 0;
            i = Pinv[Ai[p]];
            if (i > k) continue;
            Y[i] += Ax[p];
            for (; Flag[i] != k; i = Parent[i]) {
                Pattern[len++] = i;
                Flag[i] = k;
            }
            while (len > 0) Pattern[--top] = Pattern[--len];
        }
        dk = Y[k];
        scale = fabs(dk);
        Y[k] = 0.0;
        for (; top < n; ++top) {
            int j = Pattern[top], p2 = Lp[j] + Lrun[j];
            double yj = Y[j], lkj;
            Y[j] = 0.0;
            for (p = Lp[j]; p < p2; ++p) Y[Li[p]] -= Lx[p] * yj;
            lkj = yj / D[j];
            dk -= lkj * yj;
            scale += fabs(lkj * yj);
            Li[p2] = k;
            Lx[p2] = lkj;
            Lrun[j]++;
        }
        if (!(fabs(dk) > KKT_PIVOT_REL * scale) || !isfinite(dk)) {
            info[0] = MA27_SINGULAR;
            info[1] = k + 1;
            return;
        }
        D[k] = dk;
        if (dk < 0.0) ++negative;
    }
    iw[3] = 1;
    info[14] = negative; /* NEG: IPOPT's inertia check */
}

void nhmpc_kkt_ma27cd(int *n_, double *a, int *la, int *iw, int *liw, double *w, int *maxfrt, double *rhs, int *iw1,
                      int *nsteps, int *icntl, double *cntl)
{
    int n = *n_, nz, j, p;
    long long lnz;
    const int *P, *Lp, *Li;
    const double *Lx, *D;
    (void)la, (void)liw, (void)maxfrt, (void)iw1, (void)nsteps, (void)icntl, (void)cntl;
    if (n <= 0 || iw[0] != n || iw[3] != 1) return; /* not factorised: leave rhs (IPOPT checks residuals) */
    lnz = iw[1];
    nz = iw[2];
    P = iw + KKT_HEADER;
    Lp = P + n;
    Li = Lp + n + 1;
    Lx = a + nz + 2 * (long long)nz;
    D = Lx + lnz;
    for (j = 0; j < n; ++j) w[j] = rhs[P[j]];
    for (j = 0; j < n; ++j)
        for (p = Lp[j]; p < Lp[j + 1]; ++p) w[Li[p]] -= Lx[p] * w[j];
    for (j = 0; j < n; ++j) w[j] /= D[j];
    for (j = n - 1; j >= 0; --j)
        for (p = Lp[j]; p < Lp[j + 1]; ++p) w[j] -= Lx[p] * w[Li[p]];
    for (j = 0; j < n; ++j) rhs[P[j]] = w[j];
}
