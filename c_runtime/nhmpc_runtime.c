/* nhcodegen runtime: status table, timing and small numeric helpers. */
#define _POSIX_C_SOURCE 199309L
#include "nhmpc_runtime.h"

#include <math.h>
#include <time.h>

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
    default: return "unknown";
    }
}

double nhmpc_wall_time(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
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
