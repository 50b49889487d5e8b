/* Valve-delay predictor, see qempc_pred.h. Each expression is written as in
 * plant_emulator/physics.py and plant_emulator/predictor.py (same operations, same order),
 * so that the results are the same IEEE doubles (build with -ffp-contract=off). */
#include "qempc_pred.h"

#include <math.h>

#define P(i) (c->prm[(i)])

/* physics.psi */
static double psi(double r, double b, double r_lam)
{
    double q;
    if (r <= b) {
        return 1.0;
    }
    if (r >= 1.0) {
        return 0.0;
    }
    if (r > r_lam) {
        q = (r_lam - b) / (1.0 - b);
        return (sqrt(1.0 - (q * q)) * (1.0 - r)) / (1.0 - r_lam);
    }
    q = (r - b) / (1.0 - b);
    return sqrt(1.0 - (q * q));
}

/* physics.orifice_flow */
static double orifice_flow(const qempc_state_params_t *c, double p_src, double p_ch, double cv, double b)
{
    if (p_src >= p_ch) {
        return P(QEMPC_I_RHO0) * cv * psi(p_ch / p_src, b, P(QEMPC_I_RLAM)) * p_src;
    }
    return -P(QEMPC_I_RHO0) * cv * psi(p_src / p_ch, b, P(QEMPC_I_RLAM)) * p_ch;
}

double qempc_valve_flow(const qempc_state_params_t *c, double p_a, int u)
{
    if (u == c->valve_fill) {
        return orifice_flow(c, P(QEMPC_I_PS), p_a, P(QEMPC_I_CVIN), P(QEMPC_I_BVIN));
    }
    if (u == c->valve_vent) {
        return orifice_flow(c, P(QEMPC_I_P0), p_a, P(QEMPC_I_CVOUT), P(QEMPC_I_BVOUT));
    }
    return 0.0;
}

/* physics.clutch_load */
static double clutch_load(const qempc_state_params_t *c, double y)
{
    return (P(QEMPC_I_KL) * (1.0 - exp(-P(QEMPC_I_LL) * y))) - (P(QEMPC_I_ML) * y);
}

/* physics.chamber_a_pressure_rate */
static double chamber_a_rate(const qempc_state_params_t *c, double y, double v, double p_a, double w)
{
    const double vol = P(QEMPC_I_VA0) + (P(QEMPC_I_AA) * y);
    return ((-P(QEMPC_I_AA) * v * p_a) + (P(QEMPC_I_R) * P(QEMPC_I_T0) * w)) / vol;
}

/* physics.static_friction */
static double static_friction(const qempc_state_params_t *c, double v)
{
    return (P(QEMPC_I_DV) * v) + ((P(QEMPC_I_FC) * v) / sqrt((v * v) + (P(QEMPC_I_SIGM) * P(QEMPC_I_SIGM))));
}

/* physics.simplified_rhs */
static void rhs(const qempc_state_params_t *c, double y, double v, double p_a, int u,
                double *dy, double *dv, double *dp)
{
    const double force = (P(QEMPC_I_AA) * (p_a - P(QEMPC_I_P0))) - static_friction(c, v) - clutch_load(c, y);
    *dy = v;
    *dv = force / P(QEMPC_I_M);
    *dp = chamber_a_rate(c, y, v, p_a, qempc_valve_flow(c, p_a, u));
}

void qempc_simplified_rhs(const qempc_state_params_t *prm, double y, double v, double p_a, int u,
                          qempc_pstate_t *out)
{
    rhs(prm, y, v, p_a, u, &out->y, &out->v, &out->p_a);
}

/* physics._simplified_rk4 */
static void rk4(const qempc_state_params_t *c, double y, double v, double p_a, int u, double h,
                qempc_pstate_t *out)
{
    double a1;
    double b1;
    double c1;
    double a2;
    double b2;
    double c2;
    double a3;
    double b3;
    double c3;
    double a4;
    double b4;
    double c4;
    rhs(c, y, v, p_a, u, &a1, &b1, &c1);
    rhs(c, y + (0.5 * h * a1), v + (0.5 * h * b1), p_a + (0.5 * h * c1), u, &a2, &b2, &c2);
    rhs(c, y + (0.5 * h * a2), v + (0.5 * h * b2), p_a + (0.5 * h * c2), u, &a3, &b3, &c3);
    rhs(c, y + (h * a3), v + (h * b3), p_a + (h * c3), u, &a4, &b4, &c4);
    out->y = y + ((h / 6.0) * (a1 + (2.0 * a2) + (2.0 * a3) + a4));
    out->v = v + ((h / 6.0) * (b1 + (2.0 * b2) + (2.0 * b3) + b4));
    out->p_a = p_a + ((h / 6.0) * (c1 + (2.0 * c2) + (2.0 * c3) + c4));
}

/* physics.crosses_friction_band (Python's min / max) */
static int crosses_band(const qempc_state_params_t *c, double v0, double v1)
{
    const double lo = (v1 < v0) ? v1 : v0;
    const double hi = (v1 > v0) ? v1 : v0;
    const double band = 2.0 * P(QEMPC_I_SIGM);
    return (((hi - lo) > (0.5 * P(QEMPC_I_SIGM))) && (hi > -band) && (lo < band)) ? 1 : 0;
}

void qempc_simplified_step(const qempc_state_params_t *c, double y, double v, double p_a, int u,
                           double ts, int n_sub, qempc_pstate_t *out)
{
    const double h = ts / (double)n_sub;
    const int n_ref = c->pred_rk4_refine;
    int i;
    int j;
    double yk = y;
    double vk = v;
    double pk = p_a;
    qempc_pstate_t s;
    for (i = 0; i < n_sub; i++) {
        rk4(c, yk, vk, pk, u, h, &s);
        if (crosses_band(c, vk, s.v) != 0) {
            const double hf = h / (double)n_ref;
            for (j = 0; j < n_ref; j++) {
                rk4(c, yk, vk, pk, u, hf, &s);
                yk = s.y;
                vk = s.v;
                pk = s.p_a;
            }
        } else {
            yk = s.y;
            vk = s.v;
            pk = s.p_a;
        }
    }
    out->y = yk;
    out->v = vk;
    out->p_a = pk;
}

/* predictor._psi_slope */
static double psi_slope(double r, double b, double r_lam)
{
    double q;
    if ((r <= b) || (r >= 1.0)) {
        return 0.0;
    }
    if (r > r_lam) {
        q = (r_lam - b) / (1.0 - b);
        return -sqrt(1.0 - (q * q)) / (1.0 - r_lam);
    }
    q = (r - b) / (1.0 - b);
    return -q / ((1.0 - b) * sqrt(1.0 - (q * q)));
}

/* predictor._flow_slope */
static double flow_slope(const qempc_state_params_t *c, double p_a, int u)
{
    double p_src;
    double cv;
    double b;
    double k;
    double r;
    if (u == c->valve_fill) {
        p_src = P(QEMPC_I_PS);
        cv = P(QEMPC_I_CVIN);
        b = P(QEMPC_I_BVIN);
    } else if (u == c->valve_vent) {
        p_src = P(QEMPC_I_P0);
        cv = P(QEMPC_I_CVOUT);
        b = P(QEMPC_I_BVOUT);
    } else {
        return 0.0;
    }
    k = P(QEMPC_I_RHO0) * cv;
    if (p_src >= p_a) {
        return k * psi_slope(p_a / p_src, b, P(QEMPC_I_RLAM));
    }
    r = p_src / p_a;
    return -k * (psi(r, b, P(QEMPC_I_RLAM)) - (r * psi_slope(r, b, P(QEMPC_I_RLAM))));
}

/* predictor._ros4: one step h of the 4th-order Rosenbrock method */
static void ros4(const qempc_state_params_t *c, double y, double v, double p_a, int u, double h,
                 qempc_pstate_t *out)
{
    const double g = 0.5 * h;
    const double inv_h = 1.0 / h;
    double f0;
    double f1;
    double f2;
    double j10;
    double j11;
    double j12;
    double j20;
    double j21;
    double j22;
    double a;
    double b;
    double cc;
    double d;
    double q;
    double e1;
    double e2;
    double r0;
    double r1;
    double r2;
    double a10;
    double a11;
    double a12;
    double b10;
    double b11;
    double b12;
    double c10;
    double c11;
    double c12;
    double d10;
    double d11;
    double d12;
    rhs(c, y, v, p_a, u, &f0, &f1, &f2);
    { /* predictor._jacobian(y, v, p_a, u, f2, prm) */
        const double aa = P(QEMPC_I_AA);
        const double inv_m = 1.0 / P(QEMPC_I_M);
        const double sig2 = P(QEMPC_I_SIGM) * P(QEMPC_I_SIGM);
        const double s = sqrt((v * v) + sig2);
        double inv_vol;
        j10 = -((P(QEMPC_I_KL) * P(QEMPC_I_LL) * exp(-P(QEMPC_I_LL) * y)) - P(QEMPC_I_ML)) * inv_m;
        j11 = -(P(QEMPC_I_DV) + ((P(QEMPC_I_FC) * sig2) / (s * s * s))) * inv_m;
        j12 = aa * inv_m;
        inv_vol = 1.0 / (P(QEMPC_I_VA0) + (aa * y));
        j20 = -aa * f2 * inv_vol;
        j21 = -aa * p_a * inv_vol;
        j22 = ((-aa * v) + (P(QEMPC_I_R) * P(QEMPC_I_T0) * flow_slope(c, p_a, u))) * inv_vol;
    }
    a = 1.0 - (g * j11) - (g * g * j10);
    b = -g * j12;
    cc = (-g * j21) - (g * g * j20);
    d = 1.0 - (g * j22);
    q = g / ((a * d) - (b * cc));
    e1 = f1 + (g * j10 * f0);
    e2 = f2 + (g * j20 * f0);
    a11 = ((d * e1) - (b * e2)) * q;
    a12 = ((a * e2) - (cc * e1)) * q;
    a10 = g * (f0 + a11);
    rhs(c, y + (2.0 * a10), v + (2.0 * a11), p_a + (2.0 * a12), u, &f0, &f1, &f2);
    r0 = f0 - (8.0 * inv_h * a10);
    r1 = f1 - (8.0 * inv_h * a11);
    r2 = f2 - (8.0 * inv_h * a12);
    e1 = r1 + (g * j10 * r0);
    e2 = r2 + (g * j20 * r0);
    b11 = ((d * e1) - (b * e2)) * q;
    b12 = ((a * e2) - (cc * e1)) * q;
    b10 = g * (r0 + b11);
    rhs(c, y + (1.92 * a10) + (0.24 * b10), v + (1.92 * a11) + (0.24 * b11),
        p_a + (1.92 * a12) + (0.24 * b12), u, &f0, &f1, &f2);
    r0 = f0 + (inv_h * ((14.88 * a10) + (2.4 * b10)));
    r1 = f1 + (inv_h * ((14.88 * a11) + (2.4 * b11)));
    r2 = f2 + (inv_h * ((14.88 * a12) + (2.4 * b12)));
    e1 = r1 + (g * j10 * r0);
    e2 = r2 + (g * j20 * r0);
    c11 = ((d * e1) - (b * e2)) * q;
    c12 = ((a * e2) - (cc * e1)) * q;
    c10 = g * (r0 + c11);
    r0 = f0 - (inv_h * ((0.896 * a10) + (0.432 * b10) + (0.4 * c10)));
    r1 = f1 - (inv_h * ((0.896 * a11) + (0.432 * b11) + (0.4 * c11)));
    r2 = f2 - (inv_h * ((0.896 * a12) + (0.432 * b12) + (0.4 * c12)));
    e1 = r1 + (g * j10 * r0);
    e2 = r2 + (g * j20 * r0);
    d11 = ((d * e1) - (b * e2)) * q;
    d12 = ((a * e2) - (cc * e1)) * q;
    d10 = g * (r0 + d11);
    out->y = y + ((19.0 / 9.0) * a10) + (0.5 * b10) + ((25.0 / 108.0) * c10) + ((125.0 / 108.0) * d10);
    out->v = v + ((19.0 / 9.0) * a11) + (0.5 * b11) + ((25.0 / 108.0) * c11) + ((125.0 / 108.0) * d11);
    out->p_a = p_a + ((19.0 / 9.0) * a12) + (0.5 * b12) + ((25.0 / 108.0) * c12) + ((125.0 / 108.0) * d12);
}

void qempc_ros4_step(const qempc_state_params_t *c, double y, double v, double p_a, int u,
                     double duration, int n_sub, int n_refine, qempc_pstate_t *out)
{
    const double h = duration / (double)n_sub;
    int refined = 0;
    int i;
    int j;
    double yk = y; /* the state at the start of the step; its tentative end goes into out */
    double vk = v;
    double pk = p_a;
    for (i = 0; i < n_sub; i++) {
        ros4(c, yk, vk, pk, u, h, out);
        if ((n_refine > 1) && (refined == 0) && (crosses_band(c, vk, out->v) != 0)) {
            const double hf = h / (double)n_refine;
            refined = 1;
            for (j = 0; j < n_refine; j++) {
                ros4(c, yk, vk, pk, u, hf, out);
                yk = out->y;
                vk = out->v;
                pk = out->p_a;
            }
        } else {
            yk = out->y;
            vk = out->v;
            pk = out->p_a;
        }
    }
    out->y = yk;
    out->v = vk;
    out->p_a = pk;
}

int qempc_pred_init(qempc_pred_t *pred, const qempc_state_params_t *prm, int scheme)
{
    int rc = 0;
    int sch = scheme;
    if (sch == QEMPC_PRED_CONFIGURED) {
        sch = prm->pred_scheme;
    }
    if ((sch != QEMPC_PRED_RK4) && (sch != QEMPC_PRED_ROS4)) {
        sch = QEMPC_PRED_RK4;
        rc = -1;
    }
    pred->prm = prm;
    pred->scheme = sch;
    pred->n_sub = (sch == QEMPC_PRED_ROS4) ? prm->pred_ros4_substeps : prm->pred_rk4_substeps;
    pred->refine = (sch == QEMPC_PRED_ROS4) ? prm->pred_ros4_refine : prm->pred_rk4_refine;
    pred->reserved = 0;
    return rc;
}

void qempc_pred_predict(const qempc_pred_t *pred, double y, double v, double p_a, int u, qempc_pstate_t *out)
{
    const double duration = pred->prm->pred_delay;
    if (!(duration > 0.0)) {
        out->y = y;
        out->v = v;
        out->p_a = p_a;
    } else if (pred->scheme == QEMPC_PRED_ROS4) {
        qempc_ros4_step(pred->prm, y, v, p_a, u, duration, pred->n_sub, pred->refine, out);
    } else {
        qempc_simplified_step(pred->prm, y, v, p_a, u, duration, pred->n_sub, out);
    }
}

size_t qempc_pred_size(void) { return sizeof(qempc_pred_t); }
