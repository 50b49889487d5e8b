/* Velocity estimator, see qempc_est.h. Each expression is written as in runtime/estimator.py
 * (C and Python evaluate + - * / left to right with the same precedence), so that the results
 * are the same IEEE doubles. Python's min(a, b) is (b < a ? b : a), max(a, b) is (b > a ? b : a). */
#include "qempc_est.h"

#include <math.h>

void qempc_est_init(qempc_est_t *est, const qempc_state_params_t *prm)
{
    est->x0 = 0.0;
    est->x1 = 0.0;
    est->x2 = 0.0;
    est->p00 = 0.0;
    est->p01 = 0.0;
    est->p02 = 0.0;
    est->p11 = 0.0;
    est->p12 = 0.0;
    est->p22 = 0.0;
    est->fnet_prev = 0.0;
    est->innovation = 0.0;
    est->prm = prm;
    est->resets = 0u;
    est->valid = 0;
}

void qempc_est_invalidate(qempc_est_t *est)
{
    est->valid = 0;
}

/* VelocityEstimator._init */
static void est_reinit(qempc_est_t *est, double y, double fnet)
{
    const qempc_state_params_t *c = est->prm;
    est->x0 = y;
    est->x1 = 0.0;
    est->x2 = 0.0;
    est->p00 = c->r;
    est->p01 = 0.0;
    est->p02 = 0.0;
    est->p11 = c->p11_init;
    est->p12 = 0.0;
    est->p22 = c->p22_init;
    est->fnet_prev = fnet;
    est->valid = 1;
    est->innovation = 0.0;
}

/* VelocityEstimator._friction: Karnopp stick/slip friction force */
static double est_friction(const qempc_state_params_t *c, double v, double fnet)
{
    double fc = c->fc;
    if (fabs(v) < c->vs) {
        if (fabs(fnet) <= fc) {
            return fnet;
        }
        return (fnet > 0.0) ? fc : -fc;
    }
    return (v > 0.0) ? fc : -fc;
}

/* VelocityEstimator._kalman_update */
static double est_kalman(qempc_est_t *est, double y, double innov, double x0, double x1, double x2, int steps)
{
    const qempc_state_params_t *c = est->prm;
    double p00 = est->p00;
    double p01 = est->p01;
    double p02 = est->p02;
    double p11 = est->p11;
    double p12 = est->p12;
    double p22 = est->p22;
    const double f01 = c->f01;
    const double f02 = c->f02;
    const double f11 = c->f11;
    const double f12 = c->f12;
    const int n = (steps > 1) ? steps : 1;
    int i;
    double s;
    double k0;
    double k1;
    double k2;
    double x0n;
    double x1n;
    double x2n;
    for (i = 0; i < n; i++) {
        const double a01 = p01 + (f01 * p11) + (f02 * p12);
        const double a02 = p02 + (f01 * p12) + (f02 * p22);
        const double a11 = (f11 * p11) + (f12 * p12);
        const double a12 = (f11 * p12) + (f12 * p22);
        const double n00 = p00 + (f01 * p01) + (f02 * p02) + (f01 * a01) + (f02 * a02) + c->q00;
        const double n01 = (f11 * a01) + (f12 * a02) + c->q01;
        const double n02 = a02 + c->q02;
        const double n11 = (f11 * a11) + (f12 * a12) + c->q11;
        const double n12 = a12 + c->q12;
        const double n22 = p22 + c->q22;
        p00 = n00;
        p01 = n01;
        p02 = n02;
        p11 = n11;
        p12 = n12;
        p22 = n22;
    }
    s = 1.0 / (p00 + c->r);
    k0 = p00 * s;
    k1 = p01 * s;
    k2 = p02 * s;
    x0n = x0 + (k0 * innov);
    x1n = x1 + (k1 * innov);
    x2n = x2 + (k2 * innov);
    if ((x1n > 0.0) && (y >= (c->y_hi - c->stop_tol))) {
        x1n = 0.0;
    } else if ((x1n < 0.0) && (y <= (c->y_lo + c->stop_tol))) {
        x1n = 0.0;
    } else {
        /* inside the stroke: the velocity stays */
    }
    est->p00 = p00 - (k0 * p00);
    est->p01 = p01 - (k0 * p01);
    est->p02 = p02 - (k0 * p02);
    est->p11 = p11 - (k1 * p01);
    est->p12 = p12 - (k1 * p02);
    est->p22 = p22 - (k2 * p02);
    est->x0 = x0n;
    est->x1 = x1n;
    est->x2 = x2n;
    est->innovation = innov;
    return x1n;
}

double qempc_est_update(qempc_est_t *est, double y, double p_a, double p_b, int steps)
{
    const qempc_state_params_t *c = est->prm;
    const int pressure = c->est_pressure;
    double fnet;
    double x0;
    double x1;
    double x2;
    double innov;
    const double f01 = c->f01;
    const double f02 = c->f02;
    const double f11 = c->f11;
    const double f12 = c->f12;
    const double y_lo = c->y_lo;
    const double y_hi = c->y_hi;
    const double tol = c->stop_tol;
    const int n = (steps > 1) ? steps : 1;
    int i;
    if (pressure != 0) {
        fnet = ((c->aa * (p_a - c->p0)) - (c->ab * (p_b - c->p0)))
                - ((c->kl * (1.0 - exp(-c->ll * y))) - (c->ml * y));
    } else {
        fnet = 0.0;
    }
    if (!est->valid) {
        est_reinit(est, y, fnet);
        return 0.0;
    }
    x0 = est->x0;
    x1 = est->x1;
    x2 = est->x2;
    for (i = 0; i < n; i++) {
        if (!pressure) {
            const double n0 = x0 + (f01 * x1) + (f02 * x2);
            const double n1 = (f11 * x1) + (f12 * x2);
            x0 = n0;
            x1 = n1;
        } else if (((x0 >= (y_hi - tol)) && (fnet >= 0.0) && (x1 >= 0.0))
                   || ((x0 <= (y_lo + tol)) && (fnet <= 0.0) && (x1 <= 0.0))) {
            x1 = 0.0; /* held at an end stop (the force pushes into it): no motion */
        } else {
            const double fprev = (i == 0) ? est->fnet_prev : fnet;
            const double inv_m = c->inv_m;
            const double a0 = (fprev - est_friction(c, x1, fprev)) * inv_m;
            const double da = ((fnet - est_friction(c, x1, fnet)) * inv_m) - a0;
            const double n0 = x0 + (f01 * x1) + (f02 * x2) + (c->g00 * a0) + (c->g10 * da);
            const double n1 = (f11 * x1) + (f12 * x2) + (c->g01 * a0) + (c->g11 * da);
            x0 = n0;
            x1 = n1;
            if (x0 > y_hi) { /* the stops bound the stroke (as in the plant) */
                x0 = y_hi;
                x1 = (0.0 < x1) ? 0.0 : x1;   /* min(x1, 0.0) */
            } else if (x0 < y_lo) {
                x0 = y_lo;
                x1 = (0.0 > x1) ? 0.0 : x1;   /* max(x1, 0.0) */
            } else {
                /* inside the stroke */
            }
        }
    }
    est->fnet_prev = fnet;
    innov = y - x0;
    if ((innov > c->reset_innovation) || (innov < -c->reset_innovation)) {
        est->resets++;
        est_reinit(est, y, fnet);
        return 0.0;
    }
    return est_kalman(est, y, innov, x0, x1, x2, steps);
}

void qempc_est_extrapolate(const qempc_est_t *est, int steps, double *y, double *v)
{
    *y = est->x0 + (double)steps * est->prm->ts * est->x1;
    *v = est->x1;
}

double qempc_est_position(const qempc_est_t *est) { return est->x0; }
double qempc_est_velocity(const qempc_est_t *est) { return est->x1; }
double qempc_est_disturbance(const qempc_est_t *est) { return est->x2; }
double qempc_est_innovation(const qempc_est_t *est) { return est->innovation; }
int qempc_est_valid(const qempc_est_t *est) { return est->valid; }
uint32_t qempc_est_resets(const qempc_est_t *est) { return est->resets; }
size_t qempc_est_size(void) { return sizeof(qempc_est_t); }
