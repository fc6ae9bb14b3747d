/* nhcodegen runtime: a sparse LDL^T solver for IPOPT's KKT systems, behind MA27's interface.
 *
 * Why: a profile of the generated controller showed 60-70 % of each solve inside Debian's
 * MUMPS, almost all of it fixed per-call overhead (workspace save/restore, Fortran string
 * handling, allocation); the KKT systems of an MPC are small (a few hundred rows) and their
 * sparsity never changes. IPOPT 3.11 has no public interface for a custom linear solver,
 * but its HSL loader takes MA27's four routines as function pointers (LSL_setMA27), so
 * this solver plugs in as "ma27" without a shared library and without touching IPOPT.
 *
 * Method: a static pivot order chosen once per sparsity pattern (minimum degree, with the
 * rule that a multiplier row, whose diagonal is zero, becomes a pivot candidate only after
 * one of its neighbours has been eliminated and has filled that diagonal), then an
 * up-looking LDL^T without pivoting. Inertia comes from the signs of D (Sylvester's law),
 * so IPOPT's inertia correction works unchanged. A pivot lost to cancellation (|d| below
 * 1e-14 of the terms that formed it) is reported as a singular matrix: IPOPT then
 * regularises (delta_w, delta_c) and factorises again, as it does with MA27. There is no
 * growth test (MA27's threshold CNTL(1) is ignored): one at IPOPT's 1/ma27_pivtol made IPOPT
 * regularise ordinary, well-conditioned factorisations (several times the iterations);
 * IPOPT's iterative refinement and residual checks catch an inaccurate solve. The generated controllers pass a
 * stage-wise order that needs no pivoting when every variable without bounds has a positive
 * weight; the code generator picks MUMPS where that is not so (codegen.kkt_solver_choice).
 *
 * The factorisation lives only in the arrays IPOPT passes (IKEEP, IW, A), as with MA27;
 * the order hint and class hint below are process-wide, set by the adapter under its solve
 * lock. LSL_setMA27 replaces "ma27" for every IPOPT user in the process. ICNTL is ignored. */
#ifndef NHMPC_KKT_H
#define NHMPC_KKT_H

#ifdef __cplusplus
extern "C" {
#endif

/* The classes of the rows of IPOPT's augmented system, in IPOPT's order: n_x primal
 * variables, n_d slacks, n_c equality multipliers, n_d inequality multipliers, for the
 * minimum-degree fallback used when no order is given: without it (or if the dimension does
 * not match) every row is a pivot candidate from the start. The fallback is weak (a multiplier
 * filled by one shared variable can still meet a zero pivot, and IPOPT then regularises);
 * the IPOPT adapter therefore uses MUMPS whenever the generated order does not fit. */
void nhmpc_kkt_set_classes(int n_x, int n_c, int n_d);

/* A pivot order for the next analysis, known from the problem's structure (the generated
 * controller's stage-wise order): perm[k] = row eliminated k-th, 0-based. Used when its
 * length equals the matrix's order and it is a permutation; otherwise the minimum degree
 * order above. The array must stay valid until the first solve has returned. NULL clears. */
void nhmpc_kkt_set_order(const int *perm, int n);

/* MA27's calling convention (Fortran, 1-based indices, entries of either triangle,
 * duplicates summed). */
void nhmpc_kkt_ma27id(int *icntl, double *cntl);
void nhmpc_kkt_ma27ad(int *n, int *nz, const int *irn, const int *icn, int *iw, int *liw, int *ikeep, int *iw1,
                      int *nsteps, int *iflag, int *icntl, double *cntl, int *info, double *ops);
void nhmpc_kkt_ma27bd(int *n, int *nz, const int *irn, const int *icn, double *a, int *la, int *iw, int *liw,
                      int *ikeep, int *nsteps, int *maxfrt, int *iw1, int *icntl, double *cntl, int *info);
void nhmpc_kkt_ma27cd(int *n, double *a, int *la, int *iw, int *liw, double *w, int *maxfrt, double *rhs, int *iw1,
                      int *nsteps, int *icntl, double *cntl);

#ifdef __cplusplus
}
#endif

#endif
