/* Velocity estimator of the clutch in C99: runtime/estimator.py VelocityEstimator, bit for bit (issue 23).
 *
 * The Kalman filter with state s = [y, v, d] (position, velocity, disturbance acceleration; for
 * the kinematic model d is the acceleration) and measurement y. The discretised matrices are
 * constants of the generated qempc_state_params.c (ecu/qempc_gen_state.py), computed in Python by
 * the runtime's own expm / Van Loan code; the per-cycle arithmetic here is the Python's, operation
 * for operation and in the same order (build with -ffp-contract=off).
 *
 * All state is in the caller's qempc_est_t; no library calls but exp() from math.h. */
#ifndef QEMPC_EST_H
#define QEMPC_EST_H

#include <stddef.h>
#include <stdint.h>

#include "qempc_state_params.h"

/** Estimator state (caller-owned; set up with qempc_est_init). */
typedef struct {
    double x0;                            /* y [m] */
    double x1;                            /* v [m/s] */
    double x2;                            /* d [m/s^2] */
    double p00;                           /* covariance, the 6 unique entries */
    double p01;
    double p02;
    double p11;
    double p12;
    double p22;
    double fnet_prev;                     /* net force of the previous sample [N] */
    double innovation;                    /* innovation of the last update [m] */
    const qempc_state_params_t *prm;      /* the constants (not owned) */
    uint32_t resets;                      /* innovation resets (VelocityEstimator.resets) */
    int valid;                            /* 0: the next update re-initialises */
} qempc_est_t;

/** A fresh, invalid estimator with the constants prm (the Python constructor). */
void qempc_est_init(qempc_est_t *est, const qempc_state_params_t *prm);

/** One sample: predict `steps` periods (1 + lost frames; < 1 counts as 1), update with y.
 *  p_a, p_b: chamber pressures [Pa] (ignored by the kinematic model). Returns v [m/s]
 *  (0.0 after a (re)initialisation). VelocityEstimator.update. */
double qempc_est_update(qempc_est_t *est, double y, double p_a, double p_b, int steps);

/** (y, v) expected `steps` samples after the last update (velocity held; state unchanged). */
void qempc_est_extrapolate(const qempc_est_t *est, int steps, double *y, double *v);

/** Forget the state (sensor timeout): the next update re-initialises. */
void qempc_est_invalidate(qempc_est_t *est);

double qempc_est_position(const qempc_est_t *est);
double qempc_est_velocity(const qempc_est_t *est);
double qempc_est_disturbance(const qempc_est_t *est);
double qempc_est_innovation(const qempc_est_t *est);
int qempc_est_valid(const qempc_est_t *est);
uint32_t qempc_est_resets(const qempc_est_t *est);
/** sizeof(qempc_est_t), for bindings. */
size_t qempc_est_size(void);

#endif
