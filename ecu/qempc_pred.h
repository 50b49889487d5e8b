/* Valve-delay predictor of the clutch in C99: plant_emulator/predictor.py ClutchPredictor (as the
 * runtime's DelayCompensation calls it), bit for bit (issue 23).
 *
 * The 3rd-order design model (plant_emulator/physics.py simplified_rhs and the functions on its
 * call path) run ahead over the valve delay with the command in flight, by either scheme:
 *   QEMPC_PRED_RK4  event-aware classical RK4 (physics.simplified_step): n sub-steps, a sub-step
 *                   whose velocity sweeps across the friction band redone in pred_rk4_refine;
 *   QEMPC_PRED_ROS4 4th-order Rosenbrock (predictor.ros4_step), the first step crossing the band
 *                   redone in pred_ros4_refine.
 * The constants (prm, delay, sub-step counts) come from the generated qempc_state_params.c.
 * No state but the caller's qempc_pred_t; no library calls but exp() and sqrt() from math.h. */
#ifndef QEMPC_PRED_H
#define QEMPC_PRED_H

#include <stddef.h>

#include "qempc_state_params.h"

#define QEMPC_PRED_CONFIGURED (-1) /* the scheme of [predictor] (pred_scheme) */
#define QEMPC_PRED_RK4 0
#define QEMPC_PRED_ROS4 1

/** A design-model state. */
typedef struct {
    double y;   /* position [m] */
    double v;   /* velocity [m/s] */
    double p_a; /* chamber A pressure [Pa] */
} qempc_pstate_t;

/** Predictor (caller-owned; set up with qempc_pred_init). */
typedef struct {
    const qempc_state_params_t *prm; /* the constants (not owned) */
    int scheme;                      /* QEMPC_PRED_RK4 or QEMPC_PRED_ROS4 */
    int n_sub;                       /* sub-steps per prediction */
    int refine;                      /* sub-steps of a step crossing the friction band */
    int reserved;
} qempc_pred_t;

/** Bind the constants and a scheme (QEMPC_PRED_CONFIGURED: the generated pred_scheme).
 *  Returns 0, or -1 for an unknown scheme (then the predictor is set to rk4). */
int qempc_pred_init(qempc_pred_t *pred, const qempc_state_params_t *prm, int scheme);

/** The state pred_delay s ahead with valve state u (DelayCompensation.predict). Returns the
 *  input unchanged when pred_delay <= 0. */
void qempc_pred_predict(const qempc_pred_t *pred, double y, double v, double p_a, int u, qempc_pstate_t *out);

/** physics.simplified_step(y, v, p_a, u, ts, n_sub, prm) */
void qempc_simplified_step(const qempc_state_params_t *prm, double y, double v, double p_a, int u,
                           double ts, int n_sub, qempc_pstate_t *out);

/** predictor.ros4_step(y, v, p_a, u, duration, n_sub, prm, n_refine) */
void qempc_ros4_step(const qempc_state_params_t *prm, double y, double v, double p_a, int u,
                     double duration, int n_sub, int n_refine, qempc_pstate_t *out);

/** physics.simplified_rhs(y, v, p_a, u, prm) as (dy, dv, dp_A) */
void qempc_simplified_rhs(const qempc_state_params_t *prm, double y, double v, double p_a, int u,
                          qempc_pstate_t *out);

/** physics.valve_flow(p_a, u, prm) [kg/s] */
double qempc_valve_flow(const qempc_state_params_t *prm, double p_a, int u);

/** sizeof(qempc_pred_t), for bindings. */
size_t qempc_pred_size(void);

#endif
