/*
 * qempc_sig.c - the contract-table controller in C99, one entry per cycle (issue 23).
 *
 * runtime/signal_loop.py SignalLoop step by step (see qempc_sig.h for the API): the order of every
 * check and every floating-point operation is the Python's (build with -ffp-contract=off).
 */
#include "qempc_sig.h"

#include <math.h>
#include <string.h>

#include "qempc_contract.h"
#include "qempc_tree.h"

#define SIG_NAN ((double)NAN)
#define SIG_TIMEOUT_BITS (QEMPC_SIG_F_SENSOR_TIMEOUT | QEMPC_SIG_F_REF_TIMEOUT)

#if (QEMPC_TREE_N_DIM != QEMPC_SIG_N_PARAMS)
#error "the tree's x~ and the contract's [parameters] differ in length"
#endif
#if (QEMPC_TREE_N_LEAVES != QEMPC_SIG_N_LEAVES)
#error "qempc_sig_params and qempc_tree are of different trees"
#endif

static void record_reset(qempc_sig_record_t *r)
{
    uint32_t i;
    r->t = SIG_NAN;
    r->now = SIG_NAN;
    r->y = SIG_NAN;
    r->r = SIG_NAN;
    for (i = 0u; i < QEMPC_SIG_N_PARAMS; i++) {
        r->xt[i] = SIG_NAN;
    }
    r->latency = SIG_NAN;
    r->leaf = -1;
    r->depth = 0;
    r->u = 0;
    r->lost = 0;
    r->faults = 0u;
    r->mode = (uint8_t)QEMPC_SIG_MODE_INIT;
    r->triggered = 0u;
    r->clamped = 0u;
    r->feasible = 0u;
    r->miss = 0u;
    r->has_state = 0u;
}

static void filters_reset(qempc_sig_t *core)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_SIG_N_FILTERS_ALLOC; i++) {
        core->fx[i] = SIG_NAN;
        core->fv[i] = SIG_NAN;
    }
}

void qempc_sig_init(qempc_sig_t *core)
{
    uint32_t i;
    (void)memset(core, 0, sizeof(*core));
    qempc_decoder_init(&core->dec, (uint8_t)QEMPC_SIG_SYNC_FRAMES, (uint8_t)QEMPC_E2E_MAX_NO_NEW_OFF);
    qempc_encoder_init(&core->enc);
    for (i = 0u; i < QEMPC_SIG_N_RX; i++) {
        core->stale[i] = 1u; /* MessageWatchdog: every message starts stale */
        core->rx_time[i] = SIG_NAN;
    }
    filters_reset(core);
    for (i = 0u; i < QEMPC_SIG_N_CHECKS_ALLOC; i++) {
        core->chk_good[i] = SIG_NAN; /* SignalCheck: no plausible value, no frame yet */
        core->chk_last[i] = SIG_NAN;
    }
    record_reset(&core->rec);
    qempc_schedule_init(&core->sched, QEMPC_SIG_TS, QEMPC_SIG_GRACE);
    core->t0 = SIG_NAN;
    core->cyc_now = SIG_NAN;
    core->resume = QEMPC_SIG_RESUME_CYCLES;
    core->in_failsafe = 1u;
    core->valve_clean = 1u;
    core->deadline_check = 1u;
}

void qempc_sig_set_deadline_check(qempc_sig_t *core, bool on) { core->deadline_check = on ? 1u : 0u; }

void qempc_sig_set_log_fault(qempc_sig_t *core, bool on) { core->log_fault = on ? 1u : 0u; }

void qempc_sig_start(qempc_sig_t *core, double now) { qempc_schedule_start(&core->sched, now); }

/* ------------------------------------------------------------------ receive (SignalLoop._handle, _note) */
static bool all_synced(const qempc_sig_t *core)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_SIG_N_RX; i++) {
        if (core->pending_sync[i] != 0u) {
            return false;
        }
    }
    return true;
}

bool qempc_sig_receive(qempc_sig_t *core, const qempc_can_frame_t *rx, double now)
{
    qempc_decoded_t out;
    uint32_t i;
    uint32_t j;
    core->counters.frames_received = qempc_inc32(core->counters.frames_received);
    if ((rx->flags & QEMPC_FRAME_ERROR) != 0u) {
        core->counters.error_frames = qempc_inc32(core->counters.error_frames);
        return false;
    }
    if (qempc_decode(&core->dec, rx, &out) != QEMPC_RX_ACCEPTED) {
        return false;
    }
    for (i = 0u; i < QEMPC_SIG_N_RX; i++) {
        if (qempc_sig_rx[i].msg == out.message) {
            break;
        }
    }
    if (i >= QEMPC_SIG_N_RX) {
        return false; /* not a [receive] message (decoded, not stored) */
    }
    /* FrameStore.put */
    for (j = 0u; j < QEMPC_MAX_SIGNALS; j++) {
        core->value[i][j] = out.signals.value[j];
    }
    core->has[i] = 1u;
    core->rx_time[i] = now;
    core->updates[i] = qempc_inc32(core->updates[i]);
    if (qempc_sig_rx[i].trigger != 0u) {
        if (core->trigger_new != 0u) {
            core->counters.superseded_trigger_frames = qempc_inc32(core->counters.superseded_trigger_frames);
        }
        core->trigger_new = 1u;
        core->steps += 1 + (int32_t)out.lost;
        core->lost += (int32_t)out.lost;
        core->counters.lost_trigger_frames += (uint32_t)out.lost;
        qempc_schedule_trigger(&core->sched, now);
        for (j = 0u; j < QEMPC_SIG_N_RX; j++) {
            core->pending_sync[j] = qempc_sig_rx[j].sync;
        }
        core->synced = all_synced(core) ? 1u : 0u;
        return true;
    }
    if (core->pending_sync[i] != 0u) {
        core->pending_sync[i] = 0u;
        core->synced = all_synced(core) ? 1u : 0u;
    }
    return false;
}

/* ------------------------------------------------------------------ schedule (TriggeredLoop) */
int qempc_sig_due(qempc_sig_t *core, double now)
{
    return qempc_schedule_due(&core->sched, now, core->trigger_new != 0u);
}

bool qempc_sig_synced(const qempc_sig_t *core) { return core->synced != 0u; }

double qempc_sig_deadline(const qempc_sig_t *core) { return core->sched.deadline; }

const qempc_sig_record_t *qempc_sig_record(const qempc_sig_t *core) { return &core->rec; }

const qempc_sig_counters_t *qempc_sig_counters(const qempc_sig_t *core) { return &core->counters; }

const uint32_t *qempc_sig_rejections(const qempc_sig_t *core) { return core->dec.rejections; }

size_t qempc_sig_size(void) { return sizeof(qempc_sig_t); }

/* ------------------------------------------------------------------ step 1: read inputs */
/* MessageWatchdog.check: the timeout bits of the stale messages; a message that becomes stale is dropped. */
static uint16_t watchdog_check(qempc_sig_t *core, double now)
{
    uint32_t i;
    uint32_t bits = 0u;
    for (i = 0u; i < QEMPC_SIG_N_RX; i++) {
        uint8_t is_stale = ((core->has[i] == 0u) || ((now - core->rx_time[i]) > qempc_sig_rx[i].limit)) ? 1u : 0u;
        if (is_stale != 0u) {
            bits |= (uint32_t)qempc_sig_rx[i].timeout_bit;
        }
        if (is_stale != core->stale[i]) {
            core->stale[i] = is_stale;
            if (is_stale != 0u) {
                core->counters.timeouts[i] = qempc_inc32(core->counters.timeouts[i]);
                core->has[i] = 0u; /* FrameStore.drop */
                core->rx_time[i] = SIG_NAN;
            }
        }
    }
    return (uint16_t)bits;
}

/* RejectionWatch.check: the bits of the rejection reasons counted since the last call. */
static uint16_t rejection_check(qempc_sig_t *core)
{
    uint32_t r;
    uint32_t bits = 0u;
    for (r = 0u; r < QEMPC_RX_N_RESULTS; r++) {
        if (core->dec.rejections[r] != core->rej_last[r]) {
            bits |= (uint32_t)qempc_sig_reject_bit[r];
            core->rej_last[r] = core->dec.rejections[r];
        }
    }
    return (uint16_t)bits;
}

/* E2EWatch.check: FrameDecoder.check of every [receive] message, then whether a stream had a
 * REPEATED / WRONG_SEQUENCE / SYNC outcome since the last call. */
static bool e2e_check(qempc_sig_t *core)
{
    uint32_t i;
    bool broken = false;
    for (i = 0u; i < QEMPC_SIG_N_RX; i++) {
        (void)qempc_check(&core->dec, qempc_sig_rx[i].msg);
    }
    for (i = 0u; i < QEMPC_SIG_N_RX; i++) {
        const qempc_e2e_rx_t *rx = &core->dec.rx[qempc_sig_rx[i].msg];
        uint32_t n = rx->outcomes[QEMPC_E2E_REPEATED] + rx->outcomes[QEMPC_E2E_WRONG_SEQUENCE] +
                     rx->outcomes[QEMPC_E2E_SYNC];
        if (n != core->seq_seen[i]) {
            core->seq_seen[i] = n;
            broken = true;
        }
    }
    return broken;
}

static bool take_failure(qempc_sig_t *core)
{
    bool failed = core->failed != 0u;
    core->failed = 0u;
    return failed;
}

/* SignalLoop._read_inputs: the fault bits; *usable: the values may be used. */
/* Python's a == b for doubles (NaN equals nothing, -0.0 equals 0.0), without -Wfloat-equal's == */
static bool same_value(double a, double b)
{
    return (isnan(a) == 0) && (isnan(b) == 0) && !(a < b) && !(a > b);
}

/* SignalCheck.passes: value v (the rx message's update-th frame) plausible in input cycle k */
static bool check_passes(const qempc_sig_t *core, uint32_t i, double v, uint32_t update, uint32_t k)
{
    const struct qempc_sig_check *ck = &qempc_sig_checks[i];
    bool ok = (ck->lo <= v) && (v <= ck->hi);
    if (ok && (ck->max_step >= 0.0) && (isnan(core->chk_good[i]) == 0)) {
        double d = v - core->chk_good[i];
        uint32_t cycles = k - core->chk_good_cycle[i];
        if (d < 0.0) {
            d = -d;
        }
        ok = !(d > (ck->max_step * (double)cycles));
    }
    if (ok && (ck->frozen != 0u) && (update != core->chk_last_update[i]) && same_value(v, core->chk_last[i])) {
        ok = !((core->chk_same[i] + 2u) >= ck->frozen);
    }
    return ok;
}

/* SignalCheck.accept: v was used in input cycle k */
static void check_accept(qempc_sig_t *core, uint32_t i, double v, uint32_t update, uint32_t k)
{
    core->chk_good[i] = v;
    core->chk_good_cycle[i] = k;
    if (update != core->chk_last_update[i]) {
        core->chk_same[i] = same_value(v, core->chk_last[i]) ? (core->chk_same[i] + 1u) : 0u;
        core->chk_last[i] = v;
        core->chk_last_update[i] = update;
    }
}

static uint16_t read_inputs(qempc_sig_t *core, double now, bool *usable)
{
    uint32_t faults = (uint32_t)watchdog_check(core, now) | (uint32_t)rejection_check(core);
    uint32_t k = core->input_cycles;
    bool broken;
    uint32_t i;
    core->input_cycles = qempc_inc32(core->input_cycles);
    broken = e2e_check(core);
    if (take_failure(core)) {
        faults |= QEMPC_SIG_F_SEND;
    }
    if (core->log_fault != 0u) {
        faults |= QEMPC_SIG_F_LOG;
    }
    *usable = false;
    if (broken) {
        core->counters.sequence_failsafe_cycles = qempc_inc32(core->counters.sequence_failsafe_cycles);
        return (uint16_t)(faults | QEMPC_SIG_F_COUNTER);
    }
    if ((faults & SIG_TIMEOUT_BITS) != 0u) {
        return (uint16_t)faults;
    }
    for (i = 0u; i < QEMPC_SIG_N_CHECKS; i++) {
        const struct qempc_sig_check *ck = &qempc_sig_checks[i];
        double v = (core->has[ck->rx] != 0u) ? core->value[ck->rx][ck->sig] : SIG_NAN;
        if (!check_passes(core, i, v, core->updates[ck->rx], k)) {
            core->counters.implausible_cycles = qempc_inc32(core->counters.implausible_cycles);
            return (uint16_t)(faults | (uint32_t)ck->bit);
        }
    }
    for (i = 0u; i < QEMPC_SIG_N_CHECKS; i++) {
        const struct qempc_sig_check *ck = &qempc_sig_checks[i];
        check_accept(core, i, core->value[ck->rx][ck->sig], core->updates[ck->rx], k);
    }
    *usable = true;
    return (uint16_t)faults;
}

/* ------------------------------------------------------------------ step 2: x~ (SignalLoop._build_state) */
/* DerivativeFilter.update */
static void filter_update(qempc_sig_t *core, uint32_t f, double alpha, double beta, double z, int32_t steps)
{
    double dt;
    double x_pred;
    double residual;
    if (isnan(core->fx[f]) != 0) {
        core->fx[f] = z;
        core->fv[f] = 0.0;
        return;
    }
    dt = QEMPC_SIG_TS * (double)((steps > 1) ? steps : 1);
    x_pred = core->fx[f] + (core->fv[f] * dt);
    residual = z - x_pred;
    core->fx[f] = x_pred + (alpha * residual);
    core->fv[f] = core->fv[f] + ((beta / dt) * residual); /* Python: v + beta / dt * residual */
}

static bool build_state(qempc_sig_t *core, bool triggered, int32_t steps, double *xt)
{
    double r = core->value[QEMPC_SIG_REF_RX][QEMPC_SIG_REF_SIG];
    uint32_t i;
    for (i = 0u; i < QEMPC_SIG_N_PARAMS; i++) {
        const struct qempc_sig_param_desc *p = &qempc_sig_param[i];
        double s = core->value[p->rx][p->sig];
        switch (p->source) {
        case QEMPC_SIG_SRC_REFERENCE:
            xt[i] = r;
            break;
        case QEMPC_SIG_SRC_SIGNAL:
            xt[i] = s;
            break;
        case QEMPC_SIG_SRC_ERROR:
            xt[i] = r - s;
            break;
        default: /* QEMPC_SIG_SRC_DERIVATIVE */
            if (p->filter >= QEMPC_SIG_N_FILTERS_ALLOC) {
                return false;
            }
            if (triggered) {
                filter_update(core, p->filter, p->alpha, p->beta, s, steps);
            }
            if (isnan(core->fx[p->filter]) != 0) {
                return false;
            }
            xt[i] = core->fv[p->filter];
            break;
        }
    }
    for (i = 0u; i < QEMPC_SIG_N_PARAMS; i++) {
        if (isnan(xt[i]) != 0) {
            return false;
        }
    }
    return true;
}

static bool outside(const double *xt)
{
    uint32_t i;
    for (i = 0u; i < QEMPC_SIG_N_PARAMS; i++) {
        if (!((qempc_tree_box_lo[i] <= xt[i]) && (xt[i] <= qempc_tree_box_hi[i]))) {
            return true;
        }
    }
    return false;
}

/* ------------------------------------------------------------------ step 3: decide (DecisionPipeline) */
typedef struct {
    int32_t u;
    int32_t leaf;
    int32_t depth;
    uint8_t clamped;
    uint8_t feasible;
    uint8_t boundary;
    uint8_t failed;
} sig_decision_t;

static void tree_decide(const double *xt, sig_decision_t *d)
{
    int clamped = 0;
    int32_t leaf = qempc_tree_lookup(xt, &clamped);
    if ((leaf < 0) || (leaf >= (int32_t)QEMPC_SIG_N_LEAVES)) { /* a corrupt table (Python: it raised) */
        d->u = (int32_t)QEMPC_SIG_FAILSAFE;
        d->leaf = -1;
        d->depth = 0;
        d->clamped = 0u;
        d->feasible = 0u;
        d->boundary = 0u;
        d->failed = 1u;
        return;
    }
    d->u = (int32_t)qempc_tree_u(leaf);
    d->leaf = leaf;
    d->depth = (int32_t)qempc_sig_leaf_depth[leaf];
    d->clamped = (clamped != 0) ? 1u : 0u;
    d->feasible = (qempc_tree_feasible(leaf) != 0) ? 1u : 0u;
    d->boundary = (qempc_tree_boundary(leaf) != 0) ? 1u : 0u;
    d->failed = 0u;
}

/* runtime.state.resolve with SignalLoop's actions */
static void resolve(const sig_decision_t *d, bool ood, int32_t *u, uint8_t *mode, uint32_t *faults)
{
    int32_t ood_action = (int32_t)QEMPC_SIG_OOD_ACTION;
    int32_t infeasible_action = (int32_t)QEMPC_SIG_INFEASIBLE;
    uint32_t f = 0u;
    int32_t v;
    if (ood) {
        if ((ood_action != (int32_t)QEMPC_SIG_ACTION_CLAMP) && (ood_action != (int32_t)QEMPC_SIG_ACTION_LEAF)) {
            *u = ood_action;
            *mode = (uint8_t)QEMPC_SIG_MODE_OUT_OF_DOMAIN;
            *faults = QEMPC_SIG_F_OOD;
            return;
        }
        f = QEMPC_SIG_F_OOD;
    }
    if (d->feasible == 0u) {
        v = (infeasible_action == (int32_t)QEMPC_SIG_ACTION_LEAF) ? d->u : infeasible_action;
        if (v == (int32_t)QEMPC_SIG_NO_MOVE) {
            v = (int32_t)QEMPC_SIG_HOLD;
        }
        *u = v;
        *mode = (uint8_t)QEMPC_SIG_MODE_INFEASIBLE;
        *faults = QEMPC_SIG_F_INFEASIBLE | f;
        return;
    }
    v = d->u;
    if (v == (int32_t)QEMPC_SIG_NO_MOVE) {
        v = (int32_t)QEMPC_SIG_HOLD;
    }
    *u = v;
    *mode = (uint8_t)QEMPC_SIG_MODE_RUN;
    *faults = f;
}

/* runtime.recovery.Recovery.apply (faults given as 0: the bits it adds) */
static uint32_t recover(qempc_sig_t *core, int32_t level, int32_t *u, uint8_t *mode)
{
    core->counters.recovery_cycles = qempc_inc32(core->counters.recovery_cycles);
    *u = level;
    *mode = (*mode == (uint8_t)QEMPC_SIG_MODE_INFEASIBLE) ? (uint8_t)QEMPC_SIG_MODE_INFEASIBLE
                                                          : (uint8_t)QEMPC_SIG_MODE_OUT_OF_DOMAIN;
    return QEMPC_SIG_F_OOD | QEMPC_SIG_F_RECOVERY;
}

static uint32_t recovery_apply(qempc_sig_t *core, double y, bool off_nominal, int32_t *u, uint8_t *mode)
{
    if ((QEMPC_SIG_RECOVERY_ENABLED == 0) || (isnan(y) != 0)) {
        return 0u;
    }
    if (y > QEMPC_SIG_Y_MAX) {
        if (off_nominal && (y > (QEMPC_SIG_Y_MAX + QEMPC_SIG_RECOVERY_MARGIN))) {
            core->counters.recovery_vent_cycles = qempc_inc32(core->counters.recovery_vent_cycles);
            return recover(core, (int32_t)QEMPC_SIG_REC_ABOVE, u, mode);
        }
        if (*u == (int32_t)QEMPC_SIG_REC_BELOW) {
            core->counters.recovery_no_fill_cycles = qempc_inc32(core->counters.recovery_no_fill_cycles);
            return recover(core, (int32_t)QEMPC_SIG_HOLD, u, mode);
        }
        return 0u;
    }
    if (off_nominal && (y < (QEMPC_SIG_Y_MIN - QEMPC_SIG_RECOVERY_MARGIN))) {
        core->counters.recovery_fill_cycles = qempc_inc32(core->counters.recovery_fill_cycles);
        return recover(core, (int32_t)QEMPC_SIG_REC_BELOW, u, mode);
    }
    return 0u;
}

/* DecisionPipeline.decide */
static uint32_t pipeline_decide(qempc_sig_t *core, const double *xt, bool ood, double y, sig_decision_t *d,
                                int32_t *u, uint8_t *mode)
{
    uint32_t faults = 0u;
    tree_decide(xt, d);
    if (d->failed == 0u) {
        resolve(d, ood, u, mode, &faults);
    } else { /* _controller_failed */
        core->counters.controller_errors = qempc_inc32(core->counters.controller_errors);
        core->in_failsafe = 1u;
        core->resume = QEMPC_SIG_RESUME_CYCLES + 1u;
        *u = (int32_t)QEMPC_SIG_FAILSAFE;
        *mode = (uint8_t)QEMPC_SIG_MODE_FAILSAFE;
    }
    if (core->resume > 0u) { /* settling: the move is not applied yet */
        core->resume--;
        *u = (int32_t)QEMPC_SIG_FAILSAFE;
        *mode = (core->ever_ran != 0u) ? (uint8_t)QEMPC_SIG_MODE_FAILSAFE : (uint8_t)QEMPC_SIG_MODE_INIT;
    } else {
        core->in_failsafe = 0u;
        core->ever_ran = 1u;
    }
    if (d->failed == 0u) {
        faults |= recovery_apply(core, y, ood || (d->feasible == 0u) || (d->boundary != 0u), u, mode);
    }
    return faults;
}

/* DecisionPipeline.fail_safe */
static void pipeline_fail_safe(qempc_sig_t *core, int32_t *u, uint8_t *mode)
{
    core->in_failsafe = 1u;
    core->resume = QEMPC_SIG_RESUME_CYCLES;
    *u = (int32_t)QEMPC_SIG_FAILSAFE;
    *mode = (core->ever_ran != 0u) ? (uint8_t)QEMPC_SIG_MODE_FAILSAFE : (uint8_t)QEMPC_SIG_MODE_INIT;
}

/* ------------------------------------------------------------------ transmit (Sender) */
static void frame_of(qempc_can_frame_t *f, uint32_t message)
{
    (void)memset(f, 0, sizeof(*f));
    f->id = qempc_contract[message].frame_id;
    f->dlc = qempc_contract[message].length;
    f->len = qempc_contract[message].length;
}

/* Sender.command_message: the command of level u (the failsafe level's for another value). */
static void pack_command(qempc_sig_t *core, int32_t u, qempc_can_frame_t *f)
{
    uint32_t i;
    uint32_t raw = 0u;
    bool found = false;
    for (i = 0u; i < QEMPC_SIG_N_LEVELS; i++) {
        if (qempc_sig_levels[i].level == u) {
            raw = qempc_sig_levels[i].raw;
            found = true;
        }
    }
    if (!found) {
        for (i = 0u; i < QEMPC_SIG_N_LEVELS; i++) {
            if (qempc_sig_levels[i].level == (int32_t)QEMPC_SIG_FAILSAFE) {
                raw = qempc_sig_levels[i].raw;
            }
        }
    }
    frame_of(f, QEMPC_SIG_MSG_COMMAND);
    qempc_sig_pack_command(f->data, raw);
    (void)qempc_protect(&core->enc, (uint8_t)QEMPC_SIG_MSG_COMMAND, f->data, (size_t)f->len);
}

/* Sender.send_command's bookkeeping for a send that went out (sent) after send_errors failed attempts. */
static void command_sent(qempc_sig_t *core, bool sent, uint32_t send_errors)
{
    qempc_sig_counters_t *n = &core->counters;
    n->send_errors += send_errors;
    if (send_errors > 0u) {
        core->failed = 1u;
    }
    if (sent) {
        n->send_retries += send_errors;
    } else {
        if (send_errors > 0u) {
            n->send_retries += send_errors - 1u;
        }
        n->send_failures = qempc_inc32(n->send_failures);
    }
    core->valve_clean = (sent && (send_errors == 0u)) ? 1u : 0u;
}

/* The status mapping of SignalLoop (_status_mapper) and Sender.send_status; the frame into *f
 * (returns 0: skipped, off, or no room: then as a failed send). */
static size_t send_status(qempc_sig_t *core, uint32_t mode, uint16_t cycle_faults, int32_t leaf, bool final,
                          qempc_can_frame_t *f, size_t max_tx)
{
    uint16_t faults;
    uint32_t fault_value = 0u;
    uint32_t leaf_raw;
    uint32_t i;
    if (QEMPC_SIG_STATUS_ENABLED == 0) {
        (void)mode;
        (void)cycle_faults;
        (void)leaf;
        (void)final;
        (void)f;
        (void)max_tx;
        return 0u;
    }
    faults = (uint16_t)((uint32_t)cycle_faults | (uint32_t)core->pending_faults);
    if ((core->valve_clean != 0u) || final) {
        core->status_skip = 0u;
    } else if (core->status_skip > 0u) {
        core->status_skip--;
        core->counters.status_skipped = qempc_inc32(core->counters.status_skipped);
        core->pending_faults = (uint16_t)(faults | QEMPC_SIG_F_SEND);
        return 0u;
    } else {
        /* send */
    }
    if (faults != 0u) {
        for (i = 0u; i < QEMPC_SIG_N_STATUS_BITS; i++) {
            if (((uint32_t)faults & qempc_sig_status_bits[i].runtime) != 0u) {
                fault_value |= qempc_sig_status_bits[i].dbc; /* several runtime faults may share a DBC bit */
            }
        }
    }
    if (leaf < 0) {
        leaf_raw = QEMPC_SIG_NO_LEAF;
    } else {
        leaf_raw = ((uint32_t)leaf < (QEMPC_SIG_NO_LEAF - 1u)) ? (uint32_t)leaf : (QEMPC_SIG_NO_LEAF - 1u);
    }
    core->prev_backoff = core->status_backoff;
    core->sent_faults = faults;
    if (max_tx == 0u) {
        core->page_pending = 1u;
        qempc_sig_status_result(core, false);
        return 0u;
    }
    frame_of(f, QEMPC_SIG_MSG_STATUS);
    qempc_sig_pack_status(f->data, qempc_sig_mode_raw[(mode <= QEMPC_SIG_MODE_STOPPED) ? mode : QEMPC_SIG_MODE_FAILSAFE],
                          fault_value, leaf_raw);
    (void)qempc_protect(&core->enc, (uint8_t)QEMPC_SIG_MSG_STATUS, f->data, (size_t)f->len);
    core->status_backoff = 0u;
    core->pending_faults = 0u;
    core->page_pending = 1u;
    return 1u;
}

void qempc_sig_status_result(qempc_sig_t *core, bool sent)
{
    uint32_t b;
    if ((core->page_pending == 0u) || sent) {
        core->page_pending = 0u;
        return;
    }
    core->page_pending = 0u;
    b = 2u * core->prev_backoff;
    if (b < 1u) {
        b = 1u;
    }
    if (b > QEMPC_SIG_MAX_SKIP_CYCLES) {
        b = QEMPC_SIG_MAX_SKIP_CYCLES;
    }
    core->status_backoff = b;
    core->status_skip = b;
    core->pending_faults = (uint16_t)(core->sent_faults | QEMPC_SIG_F_SEND);
    core->failed = 1u;
    core->counters.send_errors = qempc_inc32(core->counters.send_errors);
    core->counters.send_failures = qempc_inc32(core->counters.send_failures);
}

/* ------------------------------------------------------------------ the cycle (SignalLoop.cycle) */
void qempc_sig_decide(qempc_sig_t *core, double now, bool triggered, qempc_can_frame_t *cmd)
{
    qempc_sig_record_t *rec = &core->rec;
    double xt[QEMPC_SIG_N_PARAMS];
    bool usable;
    uint32_t faults;
    int32_t steps;
    int32_t lost;
    int32_t u;
    uint8_t mode;
    uint32_t i;
    sig_decision_t d;

    core->page_pending = 0u;
    if (core->has_t0 == 0u) {
        core->has_t0 = 1u;
        core->t0 = now;
    }
    record_reset(rec);
    faults = (uint32_t)read_inputs(core, now, &usable);
    steps = core->steps;
    lost = core->lost;
    core->trigger_new = 0u;
    core->steps = 0;
    core->lost = 0;
    for (i = 0u; i < QEMPC_SIG_N_PARAMS; i++) {
        xt[i] = SIG_NAN;
    }
    if (!(usable && build_state(core, triggered, steps, xt))) {
        pipeline_fail_safe(core, &u, &mode);
        filters_reset(core);
        d.leaf = -1;
        d.depth = 0;
        d.clamped = 0u;
        d.feasible = 0u;
        rec->has_state = 0u;
    } else {
        bool ood = outside(xt);
        double y = triggered ? core->value[QEMPC_SIG_OUT_RX][QEMPC_SIG_OUT_SIG] : SIG_NAN;
        faults |= pipeline_decide(core, xt, ood, y, &d, &u, &mode);
        if (ood) {
            core->counters.out_of_domain_cycles = qempc_inc32(core->counters.out_of_domain_cycles);
        }
        rec->has_state = 1u;
        for (i = 0u; i < QEMPC_SIG_N_PARAMS; i++) {
            rec->xt[i] = xt[i];
        }
    }
    if (usable) {
        rec->y = core->value[QEMPC_SIG_OUT_RX][QEMPC_SIG_OUT_SIG];
        rec->r = core->value[QEMPC_SIG_REF_RX][QEMPC_SIG_REF_SIG];
    }
    rec->now = now;
    rec->t = now - core->t0;
    rec->triggered = triggered ? 1u : 0u;
    rec->leaf = d.leaf;
    rec->depth = d.depth;
    rec->clamped = d.clamped;
    rec->feasible = d.feasible;
    rec->lost = lost;
    core->cyc_now = now;
    core->cyc_triggered = triggered ? 1u : 0u;
    core->cyc_u = u;
    core->cyc_mode = mode;
    core->cyc_faults = (uint16_t)faults;
    core->cyc_leaf = d.leaf;
    pack_command(core, u, cmd);
    core->in_cycle = 1u;
}

size_t qempc_sig_actuate(qempc_sig_t *core, bool sent, uint32_t send_errors, double latency, qempc_can_frame_t *tx,
                         size_t max_tx)
{
    qempc_sig_record_t *rec = &core->rec;
    qempc_sig_counters_t *n = &core->counters;
    uint32_t faults = (uint32_t)core->cyc_faults;
    bool triggered = core->cyc_triggered != 0u;
    bool miss;
    size_t k;
    double now = core->cyc_now;

    /* SignalLoop._actuate */
    command_sent(core, sent, send_errors);
    if (take_failure(core)) {
        faults |= QEMPC_SIG_F_SEND;
    }
    miss = triggered && (core->deadline_check != 0u) && (!sent || (latency > QEMPC_SIG_REACTION_DEADLINE));
    if (miss) {
        n->deadline_misses = qempc_inc32(n->deadline_misses);
        faults |= QEMPC_SIG_F_MISS;
    }
    if (core->cyc_mode == (uint8_t)QEMPC_SIG_MODE_FAILSAFE) {
        n->failsafe_cycles = qempc_inc32(n->failsafe_cycles);
    }
    k = send_status(core, (uint32_t)core->cyc_mode, (uint16_t)faults, core->cyc_leaf, false, tx, max_tx);
    core->last_faults = (uint16_t)faults;
    /* SignalLoop._record */
    rec->u = core->cyc_u;
    rec->mode = core->cyc_mode;
    rec->faults = (uint16_t)faults;
    rec->miss = miss ? 1u : 0u;
    rec->latency = latency;
    n->cycles = qempc_inc32(n->cycles);
    /* TriggeredLoop._triggered_cycle / _watchdog_cycle */
    if (triggered) {
        n->triggered_cycles = qempc_inc32(n->triggered_cycles);
    } else {
        n->watchdog_cycles = qempc_inc32(n->watchdog_cycles);
    }
    qempc_schedule_advance(&core->sched, triggered, now);
    core->in_cycle = 0u;
    return k;
}

size_t qempc_sig_cycle(qempc_sig_t *core, double now, bool triggered, qempc_can_frame_t *tx, size_t max_tx)
{
    qempc_can_frame_t scratch;
    if (max_tx == 0u) { /* nowhere to put the command: a failed send */
        qempc_sig_decide(core, now, triggered, &scratch);
        (void)qempc_sig_actuate(core, false, 1u + QEMPC_SIG_SEND_RETRIES, SIG_NAN, &scratch, 0u);
        return 0u;
    }
    qempc_sig_decide(core, now, triggered, &tx[0]);
    return 1u + qempc_sig_actuate(core, true, 0u, SIG_NAN, &tx[1], max_tx - 1u);
}

/* ------------------------------------------------------------------ shutdown (TriggeredLoop.close) */
size_t qempc_sig_close(qempc_sig_t *core, qempc_can_frame_t *tx, size_t max_tx)
{
    size_t k = 0u;
    if (!qempc_schedule_close(&core->sched)) {
        return 0u;
    }
    if (max_tx == 0u) {
        return 0u;
    }
    pack_command(core, (int32_t)QEMPC_SIG_FAILSAFE, &tx[0]);
    command_sent(core, true, 0u);
    k = send_status(core, QEMPC_SIG_MODE_STOPPED, core->last_faults, -1, true, &tx[1], max_tx - 1u);
    core->page_pending = 0u;
    return 1u + k;
}
