/* The plant of the firmware's closed loops (plant.h). */
#include "plant.h"

#include "fw_config.h"

#define PLANT_ARGS 16
#define PLANT_IW 256
#define PLANT_W 2048
static casadi_int iw[PLANT_IW];
static double work[PLANT_W];

int plant_fits(void)
{
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    return FW_fn(step_work)(&sz_arg, &sz_res, &sz_iw, &sz_w) == 0 && sz_arg <= PLANT_ARGS && sz_res <= PLANT_ARGS
           && sz_iw <= PLANT_IW && sz_w <= PLANT_W;
}

int plant_step(const double *x, const double *u, double *x_next)
{
    const double *arg[PLANT_ARGS] = {0};
    double *res[PLANT_ARGS] = {0};
    arg[0] = x;
    arg[1] = u;
    res[0] = x_next;
    return FW_fn(step)(arg, res, iw, work, 0);
}
