/* nhcodegen runtime: an interior-point solver for the QP of one SQP step of an OCP, on a
 * Riccati factorisation of its KKT system (the algorithm of HPIPM, written for nhcodegen).
 *
 * The QP over z = [x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N] (the w layout of ocp.py):
 *
 *     min 0.5 z' H z + g' z
 *     s.t. x_0 = x0,  x_{k+1} = A_k x_k + B_k u_k + b_k  (k < N),
 *          lb <= z <= ub  (x_0 excluded: it is fixed),  lg <= C x_N <= ug
 *
 * with H block diagonal (one (nx+nu) block per stage, nx x nx at N). Mehrotra's
 * predictor-corrector on the slack form; each iteration factorises once (a backward Riccati
 * recursion with a Cholesky factor of each stage's reduced input Hessian) and solves twice.
 * Bounds with |value| >= 1e19 are absent. Pure C99, no allocation: the caller passes all
 * memory (nhmpc_ocpqp_work_size doubles and nhmpc_ocpqp_iwork_size ints of work). */
#ifndef NHMPC_QP_RICCATI_H
#define NHMPC_QP_RICCATI_H

typedef struct {
    int nx, nu, N, ng;
    /* data */
    const double *H;   /* N + 1 blocks of (nx+nu)^2, column-major over [x_k; u_k]; block N: its nx x nx
                        * top-left part (leading dimension nx + nu) */
    const double *g;   /* N (nx+nu) + nx, z-shaped */
    const double *AB;  /* N blocks nx x (nx+nu), column-major: [A_k B_k] */
    const double *b;   /* N nx */
    const double *x0;  /* nx */
    const double *C;   /* ng x nx, column-major */
    const double *lb, *ub;  /* z-shaped */
    const double *lg, *ug;  /* ng */
    /* results */
    double *z;         /* z-shaped */
    double *lam_eq;    /* (N+1) nx: multipliers of the rows [x_0 - x0; A_k x_k + B_k u_k + b_k - x_{k+1}]
                        * in CasADi's sign (Lagrangian f + lam' rows, rows written as in ocp.py's g) */
    double *lam_z;     /* z-shaped: multiplier of the box (upper minus lower, CasADi's lam_x) */
    double *lam_g;     /* ng: multiplier of the rows C x_N (upper minus lower) */
    double *work;      /* nhmpc_ocpqp_work_size(nx, nu, N, ng) doubles */
    int *iwork;        /* nhmpc_ocpqp_iwork_size(nx, nu, N, ng) ints */
    int iterations;    /* interior-point iterations of the last solve */
} nhmpc_ocpqp;

enum {
    NHMPC_QP_OK = 0,
    NHMPC_QP_MAX_ITER = 1,    /* not converged within max_iter */
    NHMPC_QP_NOT_CONVEX = 2,  /* a reduced input Hessian is not positive definite */
    NHMPC_QP_NUMERIC = 3      /* NaN or Inf on the way */
};

int nhmpc_ocpqp_work_size(int nx, int nu, int N, int ng);
int nhmpc_ocpqp_iwork_size(int nx, int nu, int N, int ng);

/* Solve; tol bounds the complementarity (mean of t lam), the slack residuals and the decay of
 * the stationarity residual. Operation count per iteration: one factorisation,
 * N ((nx+nu)^2 nx + nx^2 (nx+nu) + nu^3 / 3 + nu^2 nx + nx^2 nu) + ng nx^2 multiply-adds, and two
 * solves of O(N (nx+nu)^2 + ng nx) each. */
int nhmpc_ocpqp_solve(nhmpc_ocpqp *qp, int max_iter, double tol);

#endif
