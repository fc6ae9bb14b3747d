/* nhcodegen runtime: a C interface over IPOPT's C++ IpoptApplication.
 *
 * Why not IPOPT's own C interface (IpStdCInterface.h)? Its IpoptSolve builds a new
 * algorithm at every call: new linear-solver objects, a new symbolic factorization of
 * the KKT matrix. This adapter keeps one IpoptApplication and one TNLP for the life of
 * the controller; after the first solve it re-solves with ReOptimizeTNLP and
 * warm_start_same_structure, so the linear solver keeps its analysis of the (unchanged)
 * sparsity. The linear solver is nhcodegen's own (nhmpc_kkt.h) where IPOPT has its HSL
 * loader (Debian's 3.11 has), else MUMPS.
 *
 * Threads: solves are serialised process-wide by a lock (Debian's MUMPS is not
 * thread-safe), so several handles may be used from several threads safely. */
#ifndef NHMPC_IPOPT_H
#define NHMPC_IPOPT_H

#ifdef __cplusplus
extern "C" {
#endif

/* The NLP, as callbacks returning nonzero on success. Sparsity is 0-based triplets;
 * the Hessian is the lower triangle. Bounds must stay valid for the adapter's life. */
typedef struct {
    int n, m, nnz_jac, nnz_hess;
    const double *x_l, *x_u, *g_l, *g_u;
    const int *jac_row, *jac_col, *hess_row, *hess_col;
    int (*eval_f)(void *user, const double *x, double *obj);
    int (*eval_grad_f)(void *user, const double *x, double *grad);
    int (*eval_g)(void *user, const double *x, double *g);
    int (*eval_jac_g)(void *user, const double *x, double *values);
    int (*eval_h)(void *user, const double *x, double obj_factor, const double *lambda, double *values);
    /* optional pivot order of the KKT matrix (kkt_dim = 0: none), see nhmpc_kkt_set_order */
    int kkt_dim;
    const int *kkt_order;
} nhmpc_nlp;

typedef struct nhmpc_ipopt nhmpc_ipopt;

/* NULL on failure (out of memory, IPOPT could not initialise). */
nhmpc_ipopt *nhmpc_ipopt_create(const nhmpc_nlp *nlp, void *user);
void nhmpc_ipopt_free(nhmpc_ipopt *solver);

/* Set an IPOPT option; 1 if IPOPT accepted it, 0 otherwise. */
int nhmpc_ipopt_set_int(nhmpc_ipopt *solver, const char *name, int value);
int nhmpc_ipopt_set_num(nhmpc_ipopt *solver, const char *name, double value);
int nhmpc_ipopt_set_str(nhmpc_ipopt *solver, const char *name, const char *value);

/* The initial barrier parameter of solves that start from the last duals (warm_duals = 1);
 * solves from scratch keep mu_init. A warm start near the optimum needs a small barrier,
 * a cold start IPOPT's default. 1 on success, 0 unless mu > 0 and finite. */
int nhmpc_ipopt_set_warm_mu_init(nhmpc_ipopt *solver, double mu);

/* The linear solver of IPOPT's KKT systems: own = 1 nhcodegen's sparse LDL^T (nhmpc_kkt.h,
 * the default where IPOPT has its HSL loader), own = 0 MUMPS. 1 on success, 0 if unavailable. */
int nhmpc_ipopt_use_kkt_solver(nhmpc_ipopt *solver, int own);

/* Limit each solve to `seconds` of process CPU time (wall_clock = 0) or of wall-clock time
 * (wall_clock = 1, counted from nhmpc_time_checks.origin); 0 removes the limit. Checked at
 * every IPOPT iteration (of the restoration phase too), so a solve overruns by the iteration
 * that crosses the limit and its wind-down (see nhmpc_time_checks); a solve stopped this way returns
 * Maximum_CpuTime_Exceeded (-4). 1 on success, 0 for a negative or non-finite value. */
int nhmpc_ipopt_set_time_limit(nhmpc_ipopt *solver, int wall_clock, double seconds);

/* The time checks of one solve, on nhmpc_wall_time()'s clock. The caller sets origin (its own
 * start; the wall-clock limit counts from it) and last_check = origin, longest_gap = 0; each
 * check of the limits (every IPOPT iteration) sets last_check and keeps in longest_gap the
 * longest stretch between two consecutive ones. The caller closes the last stretch at its
 * return; then a solve that stopped at a wall-clock limit L returned within L + 2 longest_gap
 * of origin (the stretch that crossed L, then the wind-down). */
typedef struct {
    double origin, last_check, longest_gap;
} nhmpc_time_checks;

/* Solve. x: start point in, solution out (n values). mult_g (m), z_l, z_u (n): read as
 * the dual start when warm_duals is nonzero, written with the final duals. checks: as above
 * (NULL: the limit counts from this call). Returns IPOPT's ApplicationReturnStatus;
 * *objective and *iterations are always written. */
int nhmpc_ipopt_solve(nhmpc_ipopt *solver, double *x, double *mult_g, double *z_l, double *z_u, int warm_duals,
                      double *objective, int *iterations, nhmpc_time_checks *checks);

/* Lazy rows: `relaxed` is the same NLP (same n, callbacks' user) without its last rows; with
 * lazy on, a solve tries it first and keeps its solution when the left-out rows hold there (then
 * it is a KKT point of the full NLP with zero multipliers on them), else solves the full NLP from
 * the same start and keeps using it while those rows' multipliers exceed 1e-6. Options set
 * later apply to both. 1 on success, 0 otherwise (lazy = 1 needs a relaxed NLP). */
int nhmpc_ipopt_add_relaxed(nhmpc_ipopt *solver, const nhmpc_nlp *relaxed);
int nhmpc_ipopt_set_lazy(nhmpc_ipopt *solver, int on);

/* Forget what earlier solves left in the handle (IPOPT's structures and scaling, whether the
 * tail rows are needed), so the next solve runs as a new handle's first one would. 1 on success, 0 for NULL. */
int nhmpc_ipopt_forget(nhmpc_ipopt *solver);

/* Wall-clock seconds the last solve spent inside the NLP callbacks (the generated functions);
 * the rest of its time is IPOPT's own (the "IPOPT floor": the solve with free functions). */
double nhmpc_ipopt_callback_time(const nhmpc_ipopt *solver);

#ifdef __cplusplus
}
#endif

#endif
