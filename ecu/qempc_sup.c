/*
 * qempc_sup.c - the clutch runtime's supervision and decision logic (see qempc_sup.h).
 *
 * Each function names the Python it ports; the floating-point operations are the Python's,
 * in its order (build with -ffp-contract=off). Python's max(a, b) is "a unless b > a",
 * min(a, b) "a unless b < a": qempc_pymax / qempc_pymin.
 */
#include "qempc_sup.h"

#include <math.h>

#define QEMPC_NAN ((double)NAN)
#define QEMPC_INF ((double)INFINITY)

static bool feq(double a, double b)
{
    /* a == b without -Wfloat-equal (false when either is NaN) */
    return (a <= b) && (a >= b);
}

static double qempc_pymax(double a, double b)
{
    return (b > a) ? b : a;
}

static double qempc_pymin(double a, double b)
{
    return (b < a) ? b : a;
}

/* ------------------------------------------------------------------ FrameStore */
void qempc_store_init(qempc_store_t *s)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_SUP_N_INPUTS; i++) {
        s->value[i][0] = QEMPC_NAN;
        s->value[i][1] = QEMPC_NAN;
        s->rx_time[i] = QEMPC_NAN;
        s->updates[i] = 0u;
        s->has[i] = 0u;
    }
    for (i = 0u; i < 4u; i++) {
        s->reserved[i] = 0u;
    }
}

void qempc_store_put(qempc_store_t *s, uint32_t msg, double v0, double v1, double now)
{
    if (msg < QEMPC_SUP_N_INPUTS) {
        s->value[msg][0] = v0;
        s->value[msg][1] = v1;
        s->rx_time[msg] = now;
        s->updates[msg] = qempc_inc32(s->updates[msg]);
        s->has[msg] = 1u;
    }
}

void qempc_store_drop(qempc_store_t *s, uint32_t msg)
{
    if (msg < QEMPC_SUP_N_INPUTS) {
        s->has[msg] = 0u;
        s->rx_time[msg] = QEMPC_NAN;
    }
}

/* ------------------------------------------------------------------ MessageWatchdog */
void qempc_watchdog_init(qempc_watchdog_t *w)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_SUP_N_SUPERVISED; i++) {
        w->timeouts[i] = 0u;
        w->stale[i] = 1u;
        w->seen[i] = 0u;
    }
    w->reserved[0] = 0u;
    w->reserved[1] = 0u;
}

uint16_t qempc_watchdog_check(qempc_watchdog_t *w, const qempc_sup_params_t *p, qempc_store_t *s, double now)
{
    uint32_t bits = 0u;
    uint32_t i;
    for (i = 0u; i < QEMPC_SUP_N_SUPERVISED; i++) {
        bool is_stale = (s->has[i] == 0u) || ((now - s->rx_time[i]) > p->wd_limit[i]);
        bool was_stale = w->stale[i] != 0u;
        if (is_stale) {
            bits |= p->timeout_bit[i];
        }
        if (is_stale != was_stale) {
            w->stale[i] = is_stale ? 1u : 0u;
            if (is_stale) {
                w->timeouts[i] = qempc_inc32(w->timeouts[i]);
                qempc_store_drop(s, i);
            } else {
                w->seen[i] = 1u;
            }
        }
    }
    return (uint16_t)bits;
}

/* ------------------------------------------------------------------ RejectionWatch */
void qempc_rejection_watch_init(qempc_rejection_watch_t *w, const uint32_t *rejections)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_SUP_N_RX_RESULTS; i++) {
        w->last[i] = (rejections != NULL) ? rejections[i] : 0u;
    }
}

uint16_t qempc_rejection_watch_check(qempc_rejection_watch_t *w, const qempc_sup_params_t *p,
                                     const uint32_t *rejections)
{
    uint32_t bits = 0u;
    uint32_t i;
    for (i = 0u; i < QEMPC_SUP_N_RX_RESULTS; i++) {
        if (rejections[i] != w->last[i]) {
            bits |= p->reject_bit[i];
            w->last[i] = rejections[i];
        }
    }
    return (uint16_t)bits;
}

/* ------------------------------------------------------------------ E2EWatch */
uint32_t qempc_sup_sequence_errors(const qempc_e2e_rx_t *rx)
{
    return rx->outcomes[QEMPC_E2E_REPEATED] + rx->outcomes[QEMPC_E2E_WRONG_SEQUENCE] +
           rx->outcomes[QEMPC_E2E_SYNC];
}

void qempc_e2e_watch_init(qempc_e2e_watch_t *w, const uint32_t *seq_errors)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_SUP_N_SUPERVISED; i++) {
        w->seen[i] = (seq_errors != NULL) ? seq_errors[i] : 0u;
        w->broken_cycles[i] = 0u;
    }
}

uint32_t qempc_e2e_watch_check(qempc_e2e_watch_t *w, const uint32_t *seq_errors)
{
    uint32_t broken = 0u;
    uint32_t i;
    for (i = 0u; i < QEMPC_SUP_N_SUPERVISED; i++) {
        if (seq_errors[i] != w->seen[i]) {
            w->seen[i] = seq_errors[i];
            broken |= (uint32_t)1u << i;
            w->broken_cycles[i] = qempc_inc32(w->broken_cycles[i]);
        }
    }
    return broken;
}

/* ------------------------------------------------------------------ PlausibilityCheck */
void qempc_plaus_init(qempc_plaus_t *pl)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_N_CHECKS; i++) {
        pl->counts[i] = 0u;
    }
    pl->reserved0 = 0u;
    pl->y_ref = QEMPC_NAN;
    pl->t_ref = 0.0;
    pl->cand_y = QEMPC_NAN;
    pl->cand_t = QEMPC_NAN;
    pl->y_last = QEMPC_NAN;
    pl->cusum = 0.0;
    pl->residual_peak = 0.0;
    pl->cusum_peak = 0.0;
    pl->cusum_p = 0.0;
    pl->cusum_p_peak = 0.0;
    pl->pressure_peak = 0.0;
    pl->prev_y = QEMPC_NAN;
    pl->prev_v = QEMPC_NAN;
    pl->prev_pa = QEMPC_NAN;
    pl->prev_now = QEMPC_NAN;
    pl->latched_until = -QEMPC_INF;
    pl->last_jump = -QEMPC_INF;
    pl->last_rate = -QEMPC_INF;
    pl->steps = 0;
    pl->cand_steps = 0;
    pl->prev_u = 0;
    pl->same = 0u;
    pl->has_y_ref = 0u;
    pl->has_cand = 0u;
    pl->has_y_last = 0u;
    pl->stuck = 0u;
    pl->has_prev = 0u;
    pl->last_position = QEMPC_CHECK_NONE;
    pl->last_pressure = QEMPC_CHECK_NONE;
    pl->reserved = 0u;
}

static void plaus_count(qempc_plaus_t *pl, uint8_t check)
{
    pl->counts[check] = qempc_inc32(pl->counts[check]);
}

/* _reachable: y within max_velocity of y0, steps samples (or now - t0 s) after it */
static bool plaus_reachable(const qempc_sup_params_t *p, double y, double y0, double t0, int32_t steps,
                            double now)
{
    double dt = qempc_pymax((double)steps * p->ts, now - t0);
    return (steps <= 0) || (fabs(y - y0) <= (p->pl_v_max * dt));
}

static bool moving(int32_t u)
{
    return (u == (int32_t)QEMPC_VALVE_FILL) || (u == (int32_t)QEMPC_VALVE_VENT);
}

static uint8_t plaus_position(qempc_plaus_t *pl, const qempc_sup_params_t *p, double y, double now,
                              int32_t steps, int32_t u)
{
    uint8_t result = QEMPC_CHECK_NONE;
    if (!((p->pl_y_lo <= y) && (y <= p->pl_y_hi))) { /* also NaN */
        pl->steps += steps;
        pl->cand_steps += steps;
        pl->has_y_last = 0u;
        pl->same = 0u;
        result = QEMPC_CHECK_STROKE;
    } else {
        bool rejected = false;
        /* stuck: unchanged to the last bit while the valves say the piston must move */
        if ((pl->has_y_last != 0u) && feq(y, pl->y_last)) {
            if (moving(u) && (p->pl_stuck_lo < y) && (y < p->pl_stuck_hi)) {
                pl->same = qempc_inc32(pl->same);
            } else {
                pl->same = 0u;
            }
            if (pl->same >= p->pl_stuck_cycles) {
                pl->stuck = 1u;
            }
        } else {
            pl->same = 0u;
            pl->stuck = 0u;
        }
        pl->y_last = y;
        pl->has_y_last = 1u;
        /* rate against the last in-stroke sample that passed it */
        pl->steps += steps;
        if ((pl->has_y_ref != 0u) && !plaus_reachable(p, y, pl->y_ref, pl->t_ref, pl->steps, now)) {
            pl->cand_steps += steps;
            if ((pl->has_cand == 0u) || !plaus_reachable(p, y, pl->cand_y, pl->cand_t, pl->cand_steps, now)) {
                pl->cand_y = y;
                pl->cand_t = now;
                pl->has_cand = 1u;
                pl->cand_steps = 0;
                pl->last_rate = now;
                rejected = true;
                result = QEMPC_CHECK_RATE;
            }
            /* else: two samples agree with each other, not with the reference */
        }
        if (!rejected) {
            pl->y_ref = y;
            pl->t_ref = now;
            pl->has_y_ref = 1u;
            pl->steps = 0;
            pl->has_cand = 0u;
            pl->cand_steps = 0;
            result = (pl->stuck != 0u) ? QEMPC_CHECK_STUCK : QEMPC_CHECK_NONE;
        }
    }
    return result;
}

uint8_t qempc_plaus_position(qempc_plaus_t *pl, const qempc_sup_params_t *p, double y, double now,
                             int32_t steps, int32_t u_in_flight)
{
    uint8_t fail = QEMPC_CHECK_NONE;
    if (p->pl_enabled != 0u) {
        fail = plaus_position(pl, p, y, now, (steps > 1) ? steps : 1, u_in_flight);
        pl->last_position = fail;
        if (fail != QEMPC_CHECK_NONE) {
            plaus_count(pl, fail);
        }
    }
    return fail;
}

uint8_t qempc_plaus_pressure(qempc_plaus_t *pl, const qempc_sup_params_t *p, double p_a, double p_b)
{
    uint8_t fail = QEMPC_CHECK_NONE;
    if (p->pl_enabled != 0u) {
        bool ok = (p->pl_p_lo <= p_a) && (p_a <= p->pl_p_hi) && (p->pl_p_lo <= p_b) && (p_b <= p->pl_p_hi);
        fail = ok ? QEMPC_CHECK_NONE : QEMPC_CHECK_PRESSURE;
        pl->last_pressure = fail;
        if (fail != QEMPC_CHECK_NONE) {
            plaus_count(pl, fail);
        }
    }
    return fail;
}

uint16_t qempc_plaus_check(qempc_plaus_t *pl, const qempc_sup_params_t *p, bool has_y, double y, double now,
                           int32_t steps, int32_t u_in_flight, double p_a, double p_b)
{
    uint16_t bits = 0u;
    if (has_y && (qempc_plaus_position(pl, p, y, now, steps, u_in_flight) != QEMPC_CHECK_NONE)) {
        bits = (uint16_t)QEMPC_FAULT_SENSOR_IMPLAUSIBLE;
    }
    if (qempc_plaus_pressure(pl, p, p_a, p_b) != QEMPC_CHECK_NONE) {
        bits = (uint16_t)QEMPC_FAULT_SENSOR_IMPLAUSIBLE;
    }
    return bits;
}

/* _pressure_residual: measured p_A minus the design model's prediction from the previous sample */
static double plaus_pressure_residual(qempc_plaus_t *pl, const qempc_sup_params_t *p, double y, double v,
                                      double p_a, int32_t steps, int32_t u, double now,
                                      qempc_predict_pa_fn predict, void *ctx)
{
    double result = 0.0;
    bool had = pl->has_prev != 0u;
    double y0 = pl->prev_y;
    double v0 = pl->prev_v;
    double p0 = pl->prev_pa;
    int32_t u0 = pl->prev_u;
    double t0 = pl->prev_now;
    pl->prev_y = y;
    pl->prev_v = v;
    pl->prev_pa = p_a;
    pl->prev_u = u;
    pl->prev_now = now;
    pl->has_prev = 1u;
    if ((predict != NULL) && (p->pl_model_pressure != 0u) && had && (steps == 1) &&
        !(fabs(now - t0 - p->ts) > (0.5 * p->ts))) {
        double p2 = predict(ctx, y0, v0, p0, u0, u);
        if (isfinite(p2) != 0) {
            result = p_a - p2;
        }
    }
    return result;
}

uint8_t qempc_plaus_model(qempc_plaus_t *pl, const qempc_sup_params_t *p, double disturbance, double now,
                          bool jump, double y, double v, double p_a, int32_t steps, int32_t u_in_flight,
                          qempc_predict_pa_fn predict, void *ctx)
{
    uint8_t fail = QEMPC_CHECK_NONE;
    if (p->pl_model_check == 0u) {
        return QEMPC_CHECK_NONE;
    }
    if (now < pl->latched_until) {
        fail = QEMPC_CHECK_MODEL;
    } else if (jump && (qempc_pymin(now - pl->last_jump, now - pl->last_rate) < p->pl_model_latch)) {
        pl->latched_until = now + p->pl_model_latch;
        pl->last_jump = now;
        pl->cusum = 0.0;
        fail = QEMPC_CHECK_MODEL;
    } else {
        double force;
        double s;
        double dp;
        if (jump) {
            pl->last_jump = now;
        }
        force = p->pl_mass * fabs(disturbance);
        if (force > pl->residual_peak) {
            pl->residual_peak = force;
        }
        s = pl->cusum + ((force - p->pl_model_allowance) * p->ts);
        pl->cusum = (s > 0.0) ? s : 0.0;
        if (pl->cusum > pl->cusum_peak) {
            pl->cusum_peak = pl->cusum;
        }
        dp = fabs(plaus_pressure_residual(pl, p, y, v, p_a, steps, u_in_flight, now, predict, ctx));
        if (dp > pl->pressure_peak) {
            pl->pressure_peak = dp;
        }
        s = pl->cusum_p + ((dp - p->pl_model_p_allowance) * p->ts);
        pl->cusum_p = (s > 0.0) ? s : 0.0;
        if (pl->cusum_p > pl->cusum_p_peak) {
            pl->cusum_p_peak = pl->cusum_p;
        }
        if ((pl->cusum > p->pl_model_threshold) || (pl->cusum_p > p->pl_model_p_threshold)) {
            pl->cusum_p = 0.0;
            pl->latched_until = now + p->pl_model_latch;
            pl->cusum = 0.0;
            fail = QEMPC_CHECK_MODEL;
        }
    }
    pl->last_position = fail;
    if (fail != QEMPC_CHECK_NONE) {
        plaus_count(pl, fail);
    }
    return fail;
}

void qempc_plaus_forget_position(qempc_plaus_t *pl)
{
    pl->has_y_last = 0u;
    pl->same = 0u;
}

/* ------------------------------------------------------------------ ReferenceSupervisor */
bool qempc_reference_init(qempc_reference_t *rs, const qempc_sup_params_t *p, const double *dom_lo,
                          const double *dom_hi)
{
    uint32_t i;
    double lo = p->cap_lo;
    double hi = p->cap_hi;
    bool ok;
    for (i = 0u; i < QEMPC_N_REF_OUTCOMES; i++) {
        rs->counts[i] = 0u;
    }
    for (i = 0u; i < 4u; i++) {
        rs->reserved[i] = 0u;
    }
    rs->r_ref = QEMPC_NAN;
    rs->t_ref = 0.0;
    rs->t_step = -QEMPC_INF;
    rs->has_r_ref = 0u;
    rs->bad = 0u;
    rs->last = QEMPC_REF_NONE;
    if ((dom_lo != NULL) && (dom_hi != NULL)) {
        lo = qempc_pymax(lo, dom_lo[3]);
        hi = qempc_pymin(hi, dom_hi[3]);
    }
    ok = lo <= hi;
    rs->cap_lo = lo;
    rs->cap_hi = hi;
    rs->has_cap = ((p->ref_cap != 0u) && ok) ? 1u : 0u;
    return ok || (p->ref_cap == 0u);
}

double qempc_reference_limit(const qempc_reference_t *rs, double r)
{
    double out = r;
    if (rs->has_cap != 0u) {
        if (r < rs->cap_lo) {
            out = rs->cap_lo;
        } else if (r > rs->cap_hi) {
            out = rs->cap_hi;
        } else {
            out = r;
        }
    }
    return out;
}

static void ref_count(qempc_reference_t *rs, uint8_t outcome)
{
    rs->last = outcome;
    rs->counts[outcome] = qempc_inc32(rs->counts[outcome]);
}

static uint8_t ref_implausible(qempc_reference_t *rs, const qempc_sup_params_t *p, double r, double now)
{
    double r_ref;
    double t_ref;
    bool had;
    bool recent;
    if (!((p->ref_lo <= r) && (r <= p->ref_hi))) { /* also NaN */
        return QEMPC_REF_RANGE;
    }
    if (p->ref_min_step_interval <= 0.0) {
        return QEMPC_REF_NONE;
    }
    r_ref = rs->r_ref;
    t_ref = rs->t_ref;
    had = rs->has_r_ref != 0u;
    rs->r_ref = r;
    rs->t_ref = now;
    rs->has_r_ref = 1u;
    if (!had) {
        return QEMPC_REF_NONE;
    }
    recent = (now - rs->t_step) < (p->ref_min_step_interval - 1e-9);
    if (fabs(r - r_ref) > (p->ref_max_rate * qempc_pymax(now - t_ref, p->ts))) { /* a step */
        rs->t_step = now;
        rs->bad = ((rs->bad != 0u) || recent) ? 1u : 0u;
    } else if (!recent) {
        rs->bad = 0u;
    } else {
        /* a change within the rate, a step recently: unchanged */
    }
    return (rs->bad != 0u) ? QEMPC_REF_RATE : QEMPC_REF_NONE;
}

uint16_t qempc_reference_check(qempc_reference_t *rs, const qempc_sup_params_t *p, double r, double now,
                               double *r_used, bool *plausible)
{
    uint8_t fail = (p->ref_enabled != 0u) ? ref_implausible(rs, p, r, now) : QEMPC_REF_NONE;
    uint16_t bits = 0u;
    *r_used = r;
    *plausible = true;
    if (fail != QEMPC_REF_NONE) {
        ref_count(rs, fail);
        *plausible = false;
        bits = (uint16_t)QEMPC_FAULT_REFERENCE_IMPLAUSIBLE;
    } else {
        double capped = qempc_reference_limit(rs, r);
        if (!feq(capped, r)) {
            ref_count(rs, QEMPC_REF_CAPPED);
            *r_used = capped;
            bits = (uint16_t)QEMPC_FAULT_REFERENCE_IMPLAUSIBLE;
        } else {
            rs->last = QEMPC_REF_NONE;
        }
    }
    return bits;
}

uint16_t qempc_reference_preview(qempc_reference_t *rs, double r_n, double *r_n_used)
{
    double capped = qempc_reference_limit(rs, r_n);
    uint16_t bits = 0u;
    *r_n_used = r_n;
    if (!feq(capped, r_n)) {
        ref_count(rs, QEMPC_REF_CAPPED_PREVIEW);
        *r_n_used = capped;
        bits = (uint16_t)QEMPC_FAULT_REFERENCE_IMPLAUSIBLE;
    }
    return bits;
}

/* ------------------------------------------------------------------ StateBuilder */
void qempc_state_builder_init(qempc_state_builder_t *b, const qempc_sup_params_t *p, const double *dom_lo,
                              const double *dom_hi, uint8_t n)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_SUP_MAX_X; i++) {
        b->outer_lo[i] = QEMPC_NAN;
        b->outer_hi[i] = QEMPC_NAN;
    }
    for (i = 0u; i < 6u; i++) {
        b->reserved[i] = 0u;
    }
    b->has_domain = 0u;
    b->n = 0u;
    if ((dom_lo != NULL) && (dom_hi != NULL) && (n >= 4u) && (n <= QEMPC_SUP_MAX_X)) {
        b->has_domain = 1u;
        b->n = n;
        for (i = 0u; i < n; i++) {
            double w = dom_hi[i] - dom_lo[i];
            b->outer_lo[i] = dom_lo[i] - (p->domain_margin * w);
            b->outer_hi[i] = dom_hi[i] + (p->domain_margin * w);
        }
    }
}

bool qempc_state_build(const qempc_state_builder_t *b, const qempc_sup_params_t *p, double y, double v,
                       double p_a, double r, bool has_r_n, double r_n, double *xt, uint8_t *n_xt)
{
    double e = r - y;
    double es = p->e_sat;
    bool ood = false;
    if (e > es) {
        e = es;
    } else if (e < -es) {
        e = -es;
    } else {
        /* within the saturation */
    }
    xt[0] = e;
    xt[1] = v;
    xt[2] = p_a;
    xt[3] = r;
    *n_xt = 4u;
    if (has_r_n) {
        double dr = r_n - r;
        xt[4] = dr;
        *n_xt = 5u;
        if ((b->has_domain != 0u) && (b->n > 4u) && !((b->outer_lo[4] <= dr) && (dr <= b->outer_hi[4]))) {
            return true;
        }
    }
    if (b->has_domain != 0u) {
        ood = !((b->outer_lo[0] <= e) && (e <= b->outer_hi[0]) && (b->outer_lo[1] <= v) && (v <= b->outer_hi[1]) &&
                (b->outer_lo[2] <= p_a) && (p_a <= b->outer_hi[2]) && (b->outer_lo[3] <= r) &&
                (r <= b->outer_hi[3]));
    }
    return ood;
}

/* ------------------------------------------------------------------ PreviewInput */
void qempc_preview_init(qempc_preview_t *pv)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_N_PREVIEW_FALLBACKS; i++) {
        pv->fallbacks[i] = 0u;
    }
    pv->previewed = 0u;
    pv->last = QEMPC_PREVIEW_START;
    pv->reserved[0] = 0u;
    pv->reserved[1] = 0u;
    pv->reserved[2] = 0u;
}

static uint8_t preview_reason(const qempc_sup_params_t *p, const qempc_store_t *s, double now)
{
    double r_n;
    if (s->has[QEMPC_SUP_PREVIEW] == 0u) {
        return QEMPC_PREVIEW_MISSING;
    }
    if ((now - s->rx_time[QEMPC_SUP_PREVIEW]) > p->preview_limit) {
        return QEMPC_PREVIEW_STALE;
    }
    r_n = s->value[QEMPC_SUP_PREVIEW][0];
    if (!((isfinite(r_n) != 0) && (p->preview_r_lo <= r_n) && (r_n <= p->preview_r_hi))) {
        return QEMPC_PREVIEW_IMPLAUSIBLE;
    }
    if (fabs(s->value[QEMPC_SUP_PREVIEW][1] - p->preview_horizon) > p->preview_tolerance) {
        return QEMPC_PREVIEW_HORIZON;
    }
    return QEMPC_PREVIEW_USED;
}

double qempc_preview_value(qempc_preview_t *pv, const qempc_sup_params_t *p, const qempc_store_t *s,
                           double now, double r, bool *fell_back)
{
    uint8_t reason = preview_reason(p, s, now);
    double out = r;
    pv->last = reason;
    if (reason == QEMPC_PREVIEW_USED) {
        pv->previewed = qempc_inc32(pv->previewed);
        out = s->value[QEMPC_SUP_PREVIEW][0];
        *fell_back = false;
    } else {
        pv->fallbacks[reason] = qempc_inc32(pv->fallbacks[reason]);
        *fell_back = true;
    }
    return out;
}

/* ------------------------------------------------------------------ resolve, Recovery */
void qempc_resolve(const qempc_sup_params_t *p, const qempc_decision_t *d, bool out_of_domain,
                   qempc_choice_t *out)
{
    uint32_t faults = 0u;
    int32_t u;
    out->reserved = 0u;
    if (out_of_domain) {
        if ((p->ood_action != (int16_t)QEMPC_ACTION_CLAMP) && (p->ood_action != (int16_t)QEMPC_ACTION_LEAF)) {
            out->u = p->ood_action;
            out->mode = (uint8_t)QEMPC_MODE_OUT_OF_DOMAIN;
            out->faults = (uint16_t)QEMPC_FAULT_OUT_OF_DOMAIN;
            return;
        }
        faults = QEMPC_FAULT_OUT_OF_DOMAIN;
    }
    if (d->feasible == 0u) {
        u = (p->infeasible_action == (int16_t)QEMPC_ACTION_LEAF) ? d->u : (int32_t)p->infeasible_action;
        if (u == p->no_move) {
            u = p->hold;
        }
        out->u = u;
        out->mode = (uint8_t)QEMPC_MODE_INFEASIBLE;
        out->faults = (uint16_t)(QEMPC_FAULT_INFEASIBLE_LEAF | faults);
        return;
    }
    u = d->u;
    if (u == p->no_move) {
        u = p->hold;
    }
    out->u = u;
    out->mode = (uint8_t)QEMPC_MODE_RUN;
    out->faults = (uint16_t)faults;
}

void qempc_recovery_init(qempc_recovery_t *rc)
{
    rc->cycles = 0u;
    rc->vent_cycles = 0u;
    rc->fill_cycles = 0u;
    rc->no_fill_cycles = 0u;
}

static void recover(qempc_recovery_t *rc, int32_t u, qempc_choice_t *c)
{
    rc->cycles = qempc_inc32(rc->cycles);
    c->u = u;
    c->mode = (c->mode == (uint8_t)QEMPC_MODE_INFEASIBLE) ? (uint8_t)QEMPC_MODE_INFEASIBLE
                                                          : (uint8_t)QEMPC_MODE_OUT_OF_DOMAIN;
    c->faults = (uint16_t)(c->faults | QEMPC_FAULT_OUT_OF_DOMAIN | QEMPC_FAULT_CONSTRAINT_RECOVERY);
}

void qempc_recovery_apply(qempc_recovery_t *rc, const qempc_sup_params_t *p, double y, bool off_nominal,
                          qempc_choice_t *c)
{
    if ((p->recovery_enabled == 0u) || (isnan(y) != 0)) {
        return; /* NaN: nothing to recover from */
    }
    if (y > p->y_max) {
        if (off_nominal && (y > (p->y_max + p->recovery_margin))) {
            rc->vent_cycles = qempc_inc32(rc->vent_cycles);
            recover(rc, p->rec_above, c);
        } else if (c->u == p->rec_below) {
            rc->no_fill_cycles = qempc_inc32(rc->no_fill_cycles);
            recover(rc, p->rec_instead_of_below, c);
        } else {
            /* above y_max, no FILL, nominal: unchanged */
        }
        return;
    }
    if (off_nominal && (y < (p->y_min - p->recovery_margin))) {
        rc->fill_cycles = qempc_inc32(rc->fill_cycles);
        recover(rc, p->rec_below, c);
    }
}

/* ------------------------------------------------------------------ DecisionPipeline */
void qempc_pipeline_init(qempc_pipeline_t *pp, const qempc_sup_params_t *p)
{
    qempc_recovery_init(&pp->recovery);
    pp->resume = p->resume_cycles;
    pp->controller_errors = 0u;
    pp->in_failsafe = 1u;
    pp->ever_ran = 0u;
    pp->reserved[0] = 0u;
    pp->reserved[1] = 0u;
}

bool qempc_pipeline_reset_due(const qempc_pipeline_t *pp, const qempc_sup_params_t *p)
{
    return (pp->in_failsafe != 0u) && (pp->resume == p->resume_cycles);
}

void qempc_pipeline_decide(qempc_pipeline_t *pp, const qempc_sup_params_t *p, const qempc_decision_t *d,
                           bool out_of_domain, double y_measured, qempc_choice_t *out)
{
    bool ok = d->failed == 0u;
    if (ok) { /* 1.-2. decide, resolve */
        qempc_resolve(p, d, out_of_domain, out);
    } else { /* the controller failed: failsafe valve, settle and reset again */
        pp->controller_errors = qempc_inc32(pp->controller_errors);
        pp->in_failsafe = 1u;
        pp->resume = p->resume_cycles + 1u;
        out->u = p->failsafe_valve;
        out->mode = (uint8_t)QEMPC_MODE_FAILSAFE;
        out->faults = 0u;
        out->reserved = 0u;
    }
    if (pp->resume > 0u) { /* 3. settling */
        pp->resume -= 1u;
        out->u = p->failsafe_valve;
        out->mode = (pp->ever_ran != 0u) ? (uint8_t)QEMPC_MODE_FAILSAFE : (uint8_t)QEMPC_MODE_INIT;
    } else {
        pp->in_failsafe = 0u;
        pp->ever_ran = 1u;
    }
    if (ok) { /* 4. the recovery */
        qempc_choice_t rc;
        rc.u = out->u;
        rc.mode = out->mode;
        rc.faults = 0u;
        rc.reserved = 0u;
        qempc_recovery_apply(&pp->recovery, p, y_measured,
                             out_of_domain || (d->feasible == 0u) || (d->boundary != 0u), &rc);
        out->u = rc.u;
        out->mode = rc.mode;
        out->faults = (uint16_t)(out->faults | rc.faults);
    }
}

bool qempc_pipeline_fail_safe(qempc_pipeline_t *pp, const qempc_sup_params_t *p, qempc_choice_t *out)
{
    bool starts = pp->in_failsafe == 0u;
    pp->in_failsafe = 1u;
    pp->resume = p->resume_cycles;
    out->u = p->failsafe_valve;
    out->mode = (pp->ever_ran != 0u) ? (uint8_t)QEMPC_MODE_FAILSAFE : (uint8_t)QEMPC_MODE_INIT;
    out->faults = 0u;
    out->reserved = 0u;
    return starts;
}

void qempc_pipeline_settle_again(qempc_pipeline_t *pp, const qempc_sup_params_t *p)
{
    if (p->resume_cycles > pp->resume) {
        pp->resume = p->resume_cycles;
    }
    pp->in_failsafe = 1u;
}

/* ------------------------------------------------------------------ Sender (status) */
void qempc_sender_init(qempc_sender_t *s)
{
    s->status_skip = 0u;
    s->status_backoff = 0u;
    s->status_skipped = 0u;
    s->pending_faults = 0u;
    s->failed = 0u;
    s->valve_clean = 1u;
}

void qempc_sender_command(qempc_sender_t *s, bool sent, uint32_t errors)
{
    s->valve_clean = (sent && (errors == 0u)) ? 1u : 0u;
    if (errors > 0u) {
        s->failed = 1u;
    }
}

bool qempc_sender_take_failure(qempc_sender_t *s)
{
    bool failed = s->failed != 0u;
    s->failed = 0u;
    return failed;
}

bool qempc_sender_status(qempc_sender_t *s, const qempc_sup_params_t *p, uint32_t mode, uint32_t faults,
                         int32_t leaf, double compute, uint32_t deadline_misses, bool final,
                         qempc_status_page_t *page)
{
    uint32_t f;
    if (p->status_enabled == 0u) {
        return false;
    }
    f = (faults | s->pending_faults) & 0xFFFFu;
    if ((s->valve_clean != 0u) || final) {
        s->status_skip = 0u;
    } else if (s->status_skip > 0u) {
        s->status_skip -= 1u;
        s->status_skipped = qempc_inc32(s->status_skipped);
        s->pending_faults = (uint16_t)(f | QEMPC_FAULT_SEND_ERROR);
        return false;
    } else {
        /* the back-off is over: send */
    }
    page->mode = mode;
    page->fault_bits = f;
    if (leaf < 0) {
        page->leaf_index = QEMPC_NO_LEAF_RAW;
    } else {
        page->leaf_index = ((uint32_t)leaf < (QEMPC_NO_LEAF_RAW - 1u)) ? (uint32_t)leaf : (QEMPC_NO_LEAF_RAW - 1u);
    }
    page->compute_time = qempc_pymin(qempc_pymax(compute, 0.0), 0.065535);
    page->deadline_misses = (deadline_misses < 65535u) ? deadline_misses : 65535u;
    return true;
}

void qempc_sender_status_failed(qempc_sender_t *s, const qempc_sup_params_t *p, const qempc_status_page_t *page)
{
    uint32_t backoff = 2u * s->status_backoff;
    s->failed = 1u;
    if (backoff < 1u) {
        backoff = 1u;
    }
    if (p->max_skip_cycles < backoff) {
        backoff = p->max_skip_cycles;
    }
    s->status_backoff = backoff;
    s->status_skip = backoff;
    s->pending_faults = (uint16_t)(page->fault_bits | QEMPC_FAULT_SEND_ERROR);
}

void qempc_sender_status_sent(qempc_sender_t *s)
{
    s->status_backoff = 0u;
    s->pending_faults = 0u;
}

/* ------------------------------------------------------------------ the loop (runtime.loop) */
bool qempc_sup_init(qempc_sup_t *sup, const qempc_sup_params_t *p, const double *dom_lo, const double *dom_hi,
                    uint8_t n_dom, const uint32_t *rejections, const uint32_t *seq_errors)
{
    sup->p = p;
    qempc_store_init(&sup->store);
    qempc_watchdog_init(&sup->watchdog);
    qempc_rejection_watch_init(&sup->rejects, rejections);
    qempc_e2e_watch_init(&sup->e2e, seq_errors);
    qempc_plaus_init(&sup->plaus);
    qempc_preview_init(&sup->preview);
    qempc_state_builder_init(&sup->builder, p, dom_lo, dom_hi, n_dom);
    qempc_pipeline_init(&sup->pipeline, p);
    qempc_sender_init(&sup->sender);
    sup->counters.sequence_failsafe_cycles = 0u;
    sup->counters.implausible_cycles = 0u;
    sup->counters.reference_implausible_cycles = 0u;
    sup->counters.reference_capped_cycles = 0u;
    sup->counters.preview_fallback_cycles = 0u;
    sup->counters.coasting_cycles = 0u;
    sup->counters.failsafe_cycles = 0u;
    sup->counters.deadline_misses = 0u;
    sup->counters.estimator_resets = 0u;
    sup->counters.superseded_position_frames = 0u;
    sup->counters.lost_position_frames = 0u;
    sup->pos_steps = 0;
    sup->pos_lost = 0;
    sup->u_in_flight = p->failsafe_valve;
    sup->coast_steps = 0u;
    sup->est_resets_seen = 0u;
    sup->trigger_new = 0u;
    sup->reserved[0] = 0u;
    sup->reserved[1] = 0u;
    sup->reserved[2] = 0u;
    return qempc_reference_init(&sup->reference, p, dom_lo, dom_hi);
}

void qempc_sup_frame(qempc_sup_t *sup, uint32_t msg, double v0, double v1, uint32_t lost, double now)
{
    qempc_store_put(&sup->store, msg, v0, v1, now);
    if (msg == QEMPC_SUP_POSITION) { /* ControlLoop._handle: the trigger's bookkeeping */
        int32_t n = (lost < 0x7FFFu) ? (int32_t)lost : 0x7FFF;
        if (sup->trigger_new != 0u) {
            sup->counters.superseded_position_frames = qempc_inc32(sup->counters.superseded_position_frames);
        }
        sup->trigger_new = 1u;
        sup->pos_steps += 1 + n;
        sup->pos_lost += n;
        sup->counters.lost_position_frames += (uint32_t)n;
    }
}

static void cycle_init(qempc_cycle_t *c, double now, bool triggered)
{
    uint32_t i;
    c->now = now;
    c->y = QEMPC_NAN;
    c->e = QEMPC_NAN;
    c->v = QEMPC_NAN;
    c->p_a = QEMPC_NAN;
    c->p_b = QEMPC_NAN;
    c->r = QEMPC_NAN;
    c->r_n = QEMPC_NAN;
    for (i = 0u; i < QEMPC_SUP_MAX_X; i++) {
        c->xt[i] = QEMPC_NAN;
    }
    c->steps = 0;
    c->lost = 0;
    c->u = 0;
    c->leaf = -1;
    c->depth = 0;
    c->faults = 0u;
    c->triggered = triggered ? 1u : 0u;
    c->usable = 0u;
    c->has_state = 0u;
    c->ood = 0u;
    c->n_xt = 0u;
    c->mode = (uint8_t)QEMPC_MODE_INIT;
    c->clamped = 0u;
    c->feasible = 0u;
    c->miss = 0u;
    c->invalidate_estimator = 0u;
    c->state_ok = 0u;
    for (i = 0u; i < 7u; i++) {
        c->reserved[i] = 0u;
    }
}

/* _read_reference and _read_preview */
static void read_reference(qempc_sup_t *sup, qempc_cycle_t *c, double r)
{
    const qempc_sup_params_t *p = sup->p;
    bool plausible;
    uint16_t bits = qempc_reference_check(&sup->reference, p, r, c->now, &c->r, &plausible);
    bool capped = (bits != 0u) && plausible;
    if (!plausible) {
        c->usable = 0u;
        sup->counters.reference_implausible_cycles = qempc_inc32(sup->counters.reference_implausible_cycles);
    } else if (p->has_preview != 0u) {
        bool fell_back;
        uint16_t pbits;
        double r_n = qempc_preview_value(&sup->preview, p, &sup->store, c->now, c->r, &fell_back);
        if (fell_back) {
            c->faults = (uint16_t)(c->faults | QEMPC_FAULT_PREVIEW_FALLBACK);
            sup->counters.preview_fallback_cycles = qempc_inc32(sup->counters.preview_fallback_cycles);
        }
        pbits = qempc_reference_preview(&sup->reference, r_n, &c->r_n);
        bits = (uint16_t)(bits | pbits);
        capped = capped || (pbits != 0u);
    } else {
        /* no preview */
    }
    c->faults = (uint16_t)(c->faults | bits);
    if (capped) {
        sup->counters.reference_capped_cycles = qempc_inc32(sup->counters.reference_capped_cycles);
    }
}

void qempc_sup_read_inputs(qempc_sup_t *sup, qempc_cycle_t *c, double now, bool triggered,
                           const uint32_t *rejections, const uint32_t *seq_errors, bool log_fault)
{
    const qempc_sup_params_t *p = sup->p;
    uint32_t broken;
    uint32_t faults;
    cycle_init(c, now, triggered);
    faults = (uint32_t)qempc_watchdog_check(&sup->watchdog, p, &sup->store, now) |
             (uint32_t)qempc_rejection_watch_check(&sup->rejects, p, rejections);
    broken = qempc_e2e_watch_check(&sup->e2e, seq_errors);
    if (qempc_sender_take_failure(&sup->sender)) {
        faults |= QEMPC_FAULT_SEND_ERROR;
    }
    if (log_fault) {
        faults |= QEMPC_FAULT_LOG_WRITE_ERROR;
    }
    c->steps = sup->pos_steps;
    c->lost = sup->pos_lost;
    sup->trigger_new = 0u;
    sup->pos_steps = 0;
    sup->pos_lost = 0;
    c->usable = (((faults & (QEMPC_FAULT_POSITION_TIMEOUT | QEMPC_FAULT_PRESSURE_TIMEOUT |
                             QEMPC_FAULT_REFERENCE_TIMEOUT)) == 0u) &&
                 (triggered || (p->coast_allowed != 0u)))
                    ? 1u
                    : 0u;
    if (broken != 0u) { /* an input stream out of sequence: failsafe now */
        faults |= QEMPC_FAULT_COUNTER_ERROR;
        c->usable = 0u;
        sup->counters.sequence_failsafe_cycles = qempc_inc32(sup->counters.sequence_failsafe_cycles);
        if ((broken & ((uint32_t)1u << QEMPC_SUP_POSITION)) != 0u) {
            qempc_plaus_forget_position(&sup->plaus);
        }
    }
    c->faults = (uint16_t)faults;
    if (c->usable != 0u) {
        uint16_t bits;
        c->p_a = sup->store.value[QEMPC_SUP_PRESSURE][0];
        c->p_b = sup->store.value[QEMPC_SUP_PRESSURE][1];
        read_reference(sup, c, sup->store.value[QEMPC_SUP_REFERENCE][0]);
        if (triggered) {
            c->y = sup->store.value[QEMPC_SUP_POSITION][0];
        }
        bits = qempc_plaus_check(&sup->plaus, p, triggered, c->y, now, c->steps, sup->u_in_flight, c->p_a, c->p_b);
        if (bits != 0u) {
            c->faults = (uint16_t)(c->faults | bits);
            c->usable = 0u;
            sup->counters.implausible_cycles = qempc_inc32(sup->counters.implausible_cycles);
        }
    }
}

bool qempc_sup_estimated(qempc_sup_t *sup, qempc_cycle_t *c, bool was_valid, double v, double est_velocity,
                         uint32_t resets, double disturbance, qempc_predict_pa_fn predict, void *ctx)
{
    const qempc_sup_params_t *p = sup->p;
    bool jump;
    c->state_ok = 0u;
    if ((c->usable == 0u) || (c->triggered == 0u)) {
        return false;
    }
    if (!was_valid) {
        c->faults = (uint16_t)(c->faults | QEMPC_FAULT_ESTIMATOR_RESET);
    }
    c->v = v;
    jump = resets != sup->est_resets_seen;
    if (jump) {
        sup->est_resets_seen = resets;
        sup->counters.estimator_resets = resets;
        c->faults = (uint16_t)(c->faults | QEMPC_FAULT_ESTIMATOR_RESET);
        qempc_pipeline_settle_again(&sup->pipeline, p);
    }
    if (qempc_plaus_model(&sup->plaus, p, disturbance, c->now, jump, c->y, est_velocity, c->p_a, c->steps,
                          sup->u_in_flight, predict, ctx) != QEMPC_CHECK_NONE) {
        c->faults = (uint16_t)(c->faults | QEMPC_FAULT_SENSOR_IMPLAUSIBLE);
        c->usable = 0u;
        sup->counters.implausible_cycles = qempc_inc32(sup->counters.implausible_cycles);
        return false;
    }
    sup->coast_steps = 0u;
    c->state_ok = 1u;
    return true;
}

uint32_t qempc_sup_coast(qempc_sup_t *sup, qempc_cycle_t *c)
{
    if ((c->usable == 0u) || (c->triggered != 0u)) {
        c->state_ok = 0u;
        return 0u;
    }
    sup->coast_steps = qempc_inc32(sup->coast_steps);
    sup->counters.coasting_cycles = qempc_inc32(sup->counters.coasting_cycles);
    c->state_ok = 1u;
    return sup->coast_steps;
}

bool qempc_sup_state_due(const qempc_cycle_t *c)
{
    return (c->usable != 0u) && (c->state_ok != 0u) && (isnan(c->y) == 0);
}

bool qempc_sup_build_state(qempc_sup_t *sup, qempc_cycle_t *c, bool predicted, double y_pred, double v_pred,
                           double p_a_pred)
{
    const qempc_sup_params_t *p = sup->p;
    bool has_r_n = p->has_preview != 0u;
    uint8_t n;
    bool ood;
    c->has_state = 0u;
    if (!qempc_sup_state_due(c)) {
        return false;
    }
    if (!predicted) {
        ood = qempc_state_build(&sup->builder, p, c->y, c->v, c->p_a, c->r, has_r_n, c->r_n, c->xt, &n);
        c->e = c->xt[0];
    } else {
        double tmp[QEMPC_SUP_MAX_X];
        (void)qempc_state_build(&sup->builder, p, c->y, c->v, c->p_a, c->r, false, QEMPC_NAN, tmp, &n);
        c->e = tmp[0]; /* measured (for the record) */
        ood = qempc_state_build(&sup->builder, p, y_pred, v_pred, p_a_pred, c->r, has_r_n, c->r_n, c->xt, &n);
    }
    c->n_xt = n;
    c->ood = ood ? 1u : 0u;
    c->has_state = 1u;
    return true;
}

bool qempc_sup_controller_reset_due(const qempc_sup_t *sup)
{
    return qempc_pipeline_reset_due(&sup->pipeline, sup->p);
}

void qempc_sup_decide(qempc_sup_t *sup, qempc_cycle_t *c, const qempc_decision_t *d)
{
    const qempc_sup_params_t *p = sup->p;
    qempc_choice_t ch;
    if ((d == NULL) || (c->has_state == 0u)) { /* _failsafe */
        (void)qempc_pipeline_fail_safe(&sup->pipeline, p, &ch);
        c->u = ch.u;
        c->mode = ch.mode;
        c->invalidate_estimator = 1u;
        sup->coast_steps = 0u;
        return;
    }
    qempc_pipeline_decide(&sup->pipeline, p, d, c->ood != 0u, (c->triggered != 0u) ? c->y : QEMPC_NAN, &ch);
    c->u = ch.u;
    c->mode = ch.mode;
    c->faults = (uint16_t)(c->faults | ch.faults);
    if (d->failed != 0u) { /* Python's Decision of a failed controller */
        c->leaf = -1;
        c->depth = 0;
        c->clamped = 0u;
        c->feasible = 0u;
    } else {
        c->leaf = d->leaf;
        c->depth = d->depth;
        c->clamped = (d->clamped != 0u) ? 1u : 0u;
        c->feasible = (d->feasible != 0u) ? 1u : 0u;
    }
}

void qempc_sup_actuate(qempc_sup_t *sup, qempc_cycle_t *c, bool sent, bool deadline_check, double latency)
{
    const qempc_sup_params_t *p = sup->p;
    if (sent) {
        sup->u_in_flight = c->u;
    }
    if (qempc_sender_take_failure(&sup->sender)) {
        c->faults = (uint16_t)(c->faults | QEMPC_FAULT_SEND_ERROR);
    }
    if ((c->triggered != 0u) && deadline_check && (!sent || (latency > p->reaction_deadline))) {
        c->miss = 1u;
        sup->counters.deadline_misses = qempc_inc32(sup->counters.deadline_misses);
        c->faults = (uint16_t)(c->faults | QEMPC_FAULT_DEADLINE_MISS);
    }
    if (c->mode == (uint8_t)QEMPC_MODE_FAILSAFE) {
        sup->counters.failsafe_cycles = qempc_inc32(sup->counters.failsafe_cycles);
    }
}
