/* nhcodegen runtime: the parts of the controller that do not vary with the problem.
 * Hand-written, shared by every generated controller (copied into each build). */
#ifndef NHMPC_RUNTIME_H
#define NHMPC_RUNTIME_H

#ifdef __cplusplus
extern "C" {
#endif

/* Status codes returned by every nhmpc_* call (and in nhmpc_info.status).
 * 0 and 1 mean the returned input is the optimiser's; every other code comes with
 * the safe input (see nhmpc.h). Codes >= 20 mean the call itself was invalid. */
typedef enum {
    NHMPC_OK = 0,                  /* solved to the requested tolerance */
    NHMPC_OK_ACCEPTABLE = 1,       /* solved to the acceptable tolerance */
    NHMPC_INFEASIBLE = 2,          /* IPOPT detected local infeasibility */
    NHMPC_MAX_ITER = 3,            /* max_iter reached */
    NHMPC_MAX_CPU_TIME = 4,        /* max_cpu_time reached */
    NHMPC_SOLVER_FAILED = 5,       /* restoration failed, step too small, diverging, ... */
    NHMPC_NUMERIC_ERROR = 6,       /* NaN/Inf in a function evaluation */
    NHMPC_INTERNAL_ERROR = 7,      /* IPOPT internal error, exception or out of memory */
    NHMPC_INVALID_X0 = 20,         /* x0 has NaN or Inf: no solve attempted */
    NHMPC_X0_OUT_OF_BOUNDS = 21,   /* x0 lies outside the state box: no solve attempted */
    NHMPC_NULL_ARGUMENT = 22,      /* a required pointer was NULL */
    NHMPC_INVALID_OPTION = 23,     /* unknown option name or value out of range */
    NHMPC_NO_SOLUTION = 24,        /* trajectory asked for before any successful solve */
    NHMPC_OUT_OF_MEMORY = 25,      /* nhmpc_init could not allocate */
    NHMPC_INVALID_PARAMETER = 26   /* a run-time parameter is NaN, Inf or outside its box: not set */
} nhmpc_status;

/* Map an IPOPT ApplicationReturnStatus (3.11 to 3.14) onto nhmpc_status. */
int nhmpc_status_from_ipopt(int ipopt_status);

/* A short, static, human-readable name of a status (never NULL). */
const char *nhmpc_status_name(int status);

/* Monotonic wall clock in seconds. */
double nhmpc_wall_time(void);

/* Clip v into [lo, hi]; a NaN becomes the bound closest to zero (the safe side). */
double nhmpc_clip(double v, double lo, double hi);

/* 1 if every value is finite. */
int nhmpc_all_finite(const double *v, int n);

/* A tanh MLP with standardised input and output (nhcodegen/network.py):
 * y = out_mean + out_std * (W_L tanh(... tanh(W_1 (x - in_mean) / in_std + b_1) ...) + b_L).
 * W[l] is column-major dims[l + 1] x dims[l]; dims[0] = n_in, dims[n_layers] = n_out. */
typedef struct {
    int n_layers;
    const int *dims;
    const double *const *W;
    const double *const *b;
    const double *in_mean, *in_std, *out_mean, *out_std;
} nhmpc_mlp;

/* Work doubles nhmpc_mlp_eval and nhmpc_mlp_curvature need (nhmpc_mlp_work_size(m) <= n). */
int nhmpc_mlp_work_size(const nhmpc_mlp *m);

/* y = net(x) and its Jacobian J (n_out x n_in, column-major), by forward propagation of the
 * n_in input directions together; keeps the activations and their tangents in work. J NULL: y
 * only (then the work holds no tangents of x: no nhmpc_mlp_curvature until the next eval). */
void nhmpc_mlp_eval(const nhmpc_mlp *m, const double *x, double *y, double *J, double *work);

/* H = sum_i c_i d2 y_i / dx2 (n_in x n_in, symmetric) at the point of the last
 * nhmpc_mlp_eval with this work: one reverse sweep of c, and for each hidden layer
 * sum_k adj_k tanh''(z_k) dz_k/dx dz_k/dx^T (the linear maps add no curvature). */
void nhmpc_mlp_curvature(const nhmpc_mlp *m, const double *c, double *H, double *work);

#ifdef __cplusplus
}
#endif

#endif
