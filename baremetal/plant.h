/* The plant of the firmware's closed loops: the generated RK4 step of the model (NAME_step),
 * simulated in double with static work memory. */
#ifndef NHMPC_FW_PLANT_H
#define NHMPC_FW_PLANT_H

/* 1 if NAME_step fits the work memory of plant.c */
int plant_fits(void);
/* x_next = NAME_step(x, u); 0 on success */
int plant_step(const double *x, const double *u, double *x_next);

#endif
