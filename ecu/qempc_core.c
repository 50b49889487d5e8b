/*
 * qempc_core.c - the whole clutch controller in C99, one entry per cycle (issue 23).
 *
 * The order of everything is runtime/loop.py ControlLoop's (see qempc_sup.h for the steps and
 * qempc_core.h for the API); the schedule is runtime/schedule.py TriggeredLoop's, the transmit
 * side runtime/sender.py Sender's. Every floating-point operation is the Python's (build with
 * -ffp-contract=off).
 */
#include "qempc_core.h"

#include <math.h>
#include <string.h>

/* cantools lays its message structs out with implicit padding (clang -Wpadded). */
#if defined(__clang__)
#pragma clang diagnostic push
#pragma clang diagnostic ignored "-Wpadded"
#endif
#include "clutch.h"
#if defined(__clang__)
#pragma clang diagnostic pop
#endif
#include "qempc_contract.h"
#include "qempc_state_params.h"
#include "qempc_sup_params.h"
#include "qempc_tree.h"

#define CORE_NAN ((double)NAN)

#if (QEMPC_TREE_N_DIM != 4) && (QEMPC_TREE_N_DIM != 5)
#error "the tree's x~ has 4 (or, with preview, 5) entries"
#endif
#if (QEMPC_TREE_N_LEAVES != QEMPC_CORE_N_LEAVES)
#error "qempc_core_params and qempc_tree are of different trees"
#endif
#if QEMPC_CORE_CONSTANT_TREE
#include "qempc_ctree.h"
#if (QEMPC_TREE_N_DIM != 5) || (QEMPC_CTREE_N_DIM != 4) || (QEMPC_CTREE_N_LEAVES != QEMPC_CORE_N_CONSTANT_LEAVES)
#error "the constant-reference tree is the 4-entry tree of a preview problem's 5-entry tree"
#endif
#endif

static void record_reset(qempc_core_record_t *r)
{
    uint32_t i;
    r->t = CORE_NAN;
    r->now = CORE_NAN;
    r->y = CORE_NAN;
    r->e = CORE_NAN;
    r->v = CORE_NAN;
    r->p_a = CORE_NAN;
    r->p_b = CORE_NAN;
    r->r = CORE_NAN;
    r->r_n = CORE_NAN;
    r->y_pred = CORE_NAN;
    r->e_pred = CORE_NAN;
    r->v_pred = CORE_NAN;
    r->p_a_pred = CORE_NAN;
    for (i = 0u; i < QEMPC_SUP_MAX_X; i++) {
        r->xt[i] = CORE_NAN;
    }
    r->compute = 0.0;
    r->latency = CORE_NAN;
    r->leaf = -1;
    r->depth = 0;
    r->u = 0;
    r->lost = 0;
    r->faults = 0u;
    r->mode = (uint8_t)QEMPC_MODE_INIT;
    r->triggered = 0u;
    r->clamped = 0u;
    r->feasible = 0u;
    r->miss = 0u;
    r->n_xt = 0u;
}

bool qempc_core_init(qempc_core_t *core)
{
    uint32_t seq[QEMPC_SUP_N_SUPERVISED] = {0u, 0u, 0u};
    bool ok;
    (void)memset(core, 0, sizeof(*core));
    qempc_decoder_init(&core->dec, (uint8_t)QEMPC_CORE_SYNC_FRAMES, (uint8_t)QEMPC_E2E_MAX_NO_NEW_OFF);
    qempc_encoder_init(&core->enc);
    qempc_est_init(&core->est, &qempc_state_params);
    (void)qempc_pred_init(&core->pred, &qempc_state_params, QEMPC_PRED_CONFIGURED);
    ok = qempc_sup_init(&core->sup, &qempc_sup_params, qempc_tree_box_lo, qempc_tree_box_hi,
                        (uint8_t)QEMPC_TREE_N_DIM, core->dec.rejections, seq);
    record_reset(&core->rec);
    qempc_schedule_init(&core->sched, QEMPC_CORE_TS, QEMPC_CORE_GRACE);
    core->t0 = CORE_NAN;
    core->last_u = (int32_t)qempc_sup_params.failsafe_valve;
    core->last_faults = 0u;
    core->deadline_check = 1u;
    core->ok = ok ? 1u : 0u;
    return ok;
}

void qempc_core_set_deadline_check(qempc_core_t *core, bool on) { core->deadline_check = on ? 1u : 0u; }

void qempc_core_set_log_fault(qempc_core_t *core, bool on) { core->log_fault = on ? 1u : 0u; }

void qempc_core_start(qempc_core_t *core, double now) { qempc_schedule_start(&core->sched, now); }

/* ------------------------------------------------------------------ receive (ControlLoop._handle) */
bool qempc_core_receive(qempc_core_t *core, const qempc_frame_t *rx, double now)
{
    qempc_decoded_t out;
    const double *v;
    core->counters.frames_received = qempc_inc32(core->counters.frames_received);
    if ((rx->flags & QEMPC_FRAME_ERROR) != 0u) {
        core->counters.error_frames = qempc_inc32(core->counters.error_frames);
        return false;
    }
    if ((QEMPC_CORE_HAS_PREVIEW == 0) && (rx->id == qempc_contract[QEMPC_MSG_CLUTCH_PREVIEW].frame_id)) {
        return false; /* ClutchPreview without a preview problem: not even decoded */
    }
    if (qempc_decode(&core->dec, rx, &out) != QEMPC_RX_ACCEPTED) {
        return false;
    }
    v = out.signals.value;
    switch (out.message) {
    case QEMPC_MSG_CLUTCH_POSITION:
        qempc_sup_frame(&core->sup, QEMPC_SUP_POSITION, v[QEMPC_CORE_SIG_POSITION], 0.0, out.lost, now);
        qempc_schedule_trigger(&core->sched, now);
        core->synced = 0u;
        return true;
    case QEMPC_MSG_CLUTCH_PRESSURE:
        qempc_sup_frame(&core->sup, QEMPC_SUP_PRESSURE, v[QEMPC_CORE_SIG_PRESSURE_A], v[QEMPC_CORE_SIG_PRESSURE_B],
                        out.lost, now);
        core->synced = 1u;
        return false;
    case QEMPC_MSG_CLUTCH_REFERENCE:
        qempc_sup_frame(&core->sup, QEMPC_SUP_REFERENCE, v[QEMPC_CORE_SIG_REFERENCE], 0.0, out.lost, now);
        return false;
    case QEMPC_MSG_CLUTCH_PREVIEW:
        qempc_sup_frame(&core->sup, QEMPC_SUP_PREVIEW, v[QEMPC_CORE_SIG_REFERENCE_AHEAD],
                        v[QEMPC_CORE_SIG_PREVIEW_HORIZON], out.lost, now);
        return false;
    default:
        return false; /* stored by the Python, read by nothing */
    }
}

/* ------------------------------------------------------------------ schedule (TriggeredLoop) */
int qempc_core_due(qempc_core_t *core, double now)
{
    return qempc_schedule_due(&core->sched, now, core->sup.trigger_new != 0u);
}

bool qempc_core_synced(const qempc_core_t *core) { return core->synced != 0u; }

double qempc_core_deadline(const qempc_core_t *core) { return core->sched.deadline; }

const qempc_core_record_t *qempc_core_record(const qempc_core_t *core) { return &core->rec; }

const qempc_core_counters_t *qempc_core_counters(const qempc_core_t *core) { return &core->counters; }

size_t qempc_core_size(void) { return sizeof(qempc_core_t); }

/* ------------------------------------------------------------------ the design model's p_A */
/* PlausibilityCheck's pressure residual: predict(y0, v0, p0, u0, delay), then (.., u, Ts - delay). */
static double model_pa(void *ctx, double y0, double v0, double p0, int32_t u0, int32_t u)
{
    const qempc_core_t *core = (const qempc_core_t *)ctx;
    const qempc_pred_t *pred = &core->pred;
    qempc_pstate_t a;
    qempc_pstate_t b;
    qempc_pred_predict(pred, y0, v0, p0, (int)u0, &a);
#if QEMPC_CORE_MODEL_REST_POSITIVE == 0
    (void)b;
    (void)u;
    return a.p_a; /* predict() over a duration <= 0: the input unchanged */
#else
    if (pred->scheme == QEMPC_PRED_ROS4) {
        qempc_ros4_step(pred->prm, a.y, a.v, a.p_a, (int)u, QEMPC_CORE_MODEL_REST, QEMPC_CORE_MODEL_REST_SUBSTEPS,
                        pred->refine, &b);
    } else {
        qempc_simplified_step(pred->prm, a.y, a.v, a.p_a, (int)u, QEMPC_CORE_MODEL_REST,
                              QEMPC_CORE_MODEL_REST_SUBSTEPS, &b);
    }
    return b.p_a;
#endif
}

/* ------------------------------------------------------------------ the controller (ExplicitController) */
static void no_leaf(qempc_decision_t *d)
{
    d->u = 0;
    d->leaf = -1;
    d->depth = 0;
    d->clamped = 0u;
    d->feasible = 0u;
    d->boundary = 0u;
    d->failed = 1u; /* NaN (Python: ValueError) or a corrupt table */
}

static void tree_decide(const double *xt, qempc_decision_t *d)
{
    int clamped = 0;
    int32_t leaf;
    d->failed = 0u;
#if QEMPC_CORE_CONSTANT_TREE
    /* ExplicitController with constant_tree: at dr = 0 the constant-reference tree decides, its
       leaves reported after the preview tree's */
    if (xt[4] == 0.0) {
        leaf = qempc_ctree_lookup(xt, &clamped);
        if (leaf < 0) {
            no_leaf(d);
            return;
        }
        d->u = (int32_t)qempc_ctree_u(leaf);
        d->leaf = leaf + (int32_t)QEMPC_CORE_N_LEAVES;
        d->depth = (int32_t)qempc_core_constant_leaf_depth[leaf];
        d->clamped = (clamped != 0) ? 1u : 0u;
        d->feasible = (qempc_ctree_feasible(leaf) != 0) ? 1u : 0u;
        d->boundary = (qempc_ctree_boundary(leaf) != 0) ? 1u : 0u;
        return;
    }
#endif
    leaf = qempc_tree_lookup(xt, &clamped);
    if (leaf < 0) {
        no_leaf(d);
        return;
    }
    d->u = (int32_t)qempc_tree_u(leaf);
    d->leaf = leaf;
    d->depth = (int32_t)qempc_core_leaf_depth[leaf];
    d->clamped = (clamped != 0) ? 1u : 0u;
    d->feasible = (qempc_tree_feasible(leaf) != 0) ? 1u : 0u;
    d->boundary = (qempc_tree_boundary(leaf) != 0) ? 1u : 0u;
}

/* ------------------------------------------------------------------ transmit (Sender) */
static void frame_of(qempc_frame_t *f, uint8_t message)
{
    (void)memset(f, 0, sizeof(*f));
    f->id = qempc_contract[message].frame_id;
    f->dlc = qempc_contract[message].length;
    f->len = qempc_contract[message].length;
}

static bool is_level(int32_t u)
{
    return (u == (int32_t)QEMPC_VALVE_VENT) || (u == (int32_t)QEMPC_VALVE_HOLD) || (u == (int32_t)QEMPC_VALVE_FILL);
}

/* Sender.command_message: the ValveCommand of level u (the failsafe level for another value). */
static void pack_valve(qempc_core_t *core, int32_t u, qempc_frame_t *f)
{
    struct clutch_valve_command_t m;
    int32_t level = is_level(u) ? u : (int32_t)core->sup.p->failsafe_valve;
    frame_of(f, (uint8_t)QEMPC_MSG_VALVE_COMMAND);
    (void)clutch_valve_command_init(&m);
    m.valve_state = (uint8_t)level;
    (void)clutch_valve_command_pack(f->data, &m, (size_t)f->len);
    (void)qempc_protect(&core->enc, (uint8_t)QEMPC_MSG_VALVE_COMMAND, f->data, (size_t)f->len);
}

/* cantools' LinearConversion.numeric_scaled_to_raw: round((value - offset) / scale), half to even. */
static uint16_t compute_raw(double seconds)
{
    double x = (seconds - QEMPC_CORE_COMPUTE_OFFSET) / QEMPC_CORE_COMPUTE_SCALE;
    double f;
    double d;
    uint32_t r;
    if (!(x > 0.0)) {
        return 0u;
    }
    if (x > 65535.0) {
        return 0xFFFFu;
    }
    f = floor(x);
    d = x - f;
    r = (uint32_t)f;
    if ((d > 0.5) || (!(d < 0.5) && ((r & 1u) != 0u))) {
        r += 1u;
    }
    return (r > 0xFFFFu) ? (uint16_t)0xFFFFu : (uint16_t)r;
}

/* FrameEncoder.encode_pages("ControllerStatus", ...): page 0 (LeafIndex), page 1 (timing). */
static void pack_status(qempc_core_t *core, uint8_t page, qempc_frame_t *f)
{
    struct clutch_controller_status_t m;
    const qempc_status_page_t *pg = &core->page;
    frame_of(f, (uint8_t)QEMPC_MSG_CONTROLLER_STATUS);
    (void)clutch_controller_status_init(&m);
    m.status_page = page;
    m.mode = (uint8_t)pg->mode;
    m.fault_bits = (uint16_t)pg->fault_bits;
    m.leaf_index = pg->leaf_index;
    m.compute_time = compute_raw(pg->compute_time);
    m.deadline_misses = (uint16_t)pg->deadline_misses;
    (void)clutch_controller_status_pack(f->data, &m, (size_t)f->len);
    (void)qempc_protect(&core->enc, (uint8_t)QEMPC_MSG_CONTROLLER_STATUS, f->data, (size_t)f->len);
}

/* The status pages of *page into tx (both, or none when there is no room: then as a failed send). */
static size_t send_pages(qempc_core_t *core, qempc_frame_t *tx, size_t max_tx)
{
    core->prev_backoff = core->sup.sender.status_backoff;
    if (max_tx < 2u) {
        qempc_sender_status_failed(&core->sup.sender, core->sup.p, &core->page);
        core->counters.send_errors = qempc_inc32(core->counters.send_errors);
        core->counters.send_failures = qempc_inc32(core->counters.send_failures);
        core->page_pending = 0u;
        return 0u;
    }
    pack_status(core, 0u, &tx[0]);
    pack_status(core, 1u, &tx[1]);
    qempc_sender_status_sent(&core->sup.sender);
    core->page_pending = 1u;
    return 2u;
}

void qempc_core_status_result(qempc_core_t *core, size_t n_sent)
{
    if ((core->page_pending == 0u) || (n_sent >= 2u)) {
        return;
    }
    core->page_pending = 0u;
    core->sup.sender.status_backoff = core->prev_backoff; /* as before qempc_sender_status_sent */
    qempc_sender_status_failed(&core->sup.sender, core->sup.p, &core->page);
    core->counters.send_errors = qempc_inc32(core->counters.send_errors);
    core->counters.send_failures = qempc_inc32(core->counters.send_failures);
}

/* ------------------------------------------------------------------ the cycle (ControlLoop.cycle) */
void qempc_core_decide(qempc_core_t *core, double now, bool triggered, qempc_frame_t *cmd)
{
    /* The supervised messages in the order of qempc_sup (position, pressure, reference). */
    static const uint8_t supervised_msg[QEMPC_SUP_N_SUPERVISED] = {
        (uint8_t)QEMPC_MSG_CLUTCH_POSITION, (uint8_t)QEMPC_MSG_CLUTCH_PRESSURE, (uint8_t)QEMPC_MSG_CLUTCH_REFERENCE};
    qempc_sup_t *sup = &core->sup;
    qempc_cycle_t *c = &core->cyc;
    qempc_core_record_t *rec = &core->rec;
    uint32_t seq[QEMPC_SUP_N_SUPERVISED];
    uint32_t i;

    core->page_pending = 0u;
    if (core->has_t0 == 0u) {
        core->has_t0 = 1u;
        core->t0 = now;
    }
    record_reset(rec);
    /* step 1: read inputs (E2EWatch.check: FrameDecoder.check of every checked message) */
    (void)qempc_check(&core->dec, (uint8_t)QEMPC_MSG_CLUTCH_POSITION);
    (void)qempc_check(&core->dec, (uint8_t)QEMPC_MSG_CLUTCH_PRESSURE);
    (void)qempc_check(&core->dec, (uint8_t)QEMPC_MSG_CLUTCH_REFERENCE);
    if (QEMPC_CORE_HAS_PREVIEW != 0) {
        (void)qempc_check(&core->dec, (uint8_t)QEMPC_MSG_CLUTCH_PREVIEW);
    }
    for (i = 0u; i < QEMPC_SUP_N_SUPERVISED; i++) {
        seq[i] = qempc_sup_sequence_errors(&core->dec.rx[supervised_msg[i]]);
    }
    qempc_sup_read_inputs(sup, c, now, triggered, core->dec.rejections, seq, core->log_fault != 0u);
    if (core->ok == 0u) { /* no usable configuration: the failsafe valve only */
        c->usable = 0u;
    }
    /* step 2: build the state */
    if ((c->usable != 0u) && (c->triggered != 0u)) {
        bool was_valid = qempc_est_valid(&core->est) != 0;
        double v = qempc_est_update(&core->est, c->y, c->p_a, c->p_b, (int)c->steps);
        (void)qempc_sup_estimated(sup, c, was_valid, v, qempc_est_velocity(&core->est), qempc_est_resets(&core->est),
                                  qempc_est_disturbance(&core->est),
                                  (QEMPC_CORE_MODEL_PRESSURE != 0) ? model_pa : NULL, core);
    } else if ((c->usable != 0u) && (qempc_est_valid(&core->est) != 0)) {
        uint32_t n = qempc_sup_coast(sup, c);
        qempc_est_extrapolate(&core->est, (int)n, &c->y, &c->v);
    } else {
        /* no state */
    }
    if (qempc_sup_state_due(c)) {
        qempc_pstate_t ps;
        bool predicted = QEMPC_CORE_COMPENSATE != 0;
        ps.y = c->y;
        ps.v = c->v;
        ps.p_a = c->p_a;
        if (predicted) {
            qempc_pred_predict(&core->pred, c->y, c->v, c->p_a, (int)sup->u_in_flight, &ps);
        }
        if (qempc_sup_build_state(sup, c, predicted, ps.y, ps.v, ps.p_a) && predicted) {
            rec->y_pred = ps.y;
            rec->v_pred = ps.v;
            rec->p_a_pred = ps.p_a;
            rec->e_pred = c->xt[0];
        }
    }
    /* step 3: decide */
    if (c->has_state != 0u) {
        qempc_decision_t d;
        (void)qempc_sup_controller_reset_due(sup); /* the explicit controller has no state to reset */
        tree_decide(c->xt, &d);
        qempc_sup_decide(sup, c, &d);
        core->counters.controller_errors = sup->pipeline.controller_errors;
    } else {
        qempc_sup_decide(sup, c, NULL);
    }
    if (c->invalidate_estimator != 0u) {
        qempc_est_invalidate(&core->est);
    }
    pack_valve(core, c->u, cmd);
    core->in_cycle = 1u;
}

size_t qempc_core_actuate(qempc_core_t *core, bool sent, uint32_t send_errors, double latency, double compute,
                          qempc_frame_t *tx, size_t max_tx)
{
    qempc_sup_t *sup = &core->sup;
    qempc_cycle_t *c = &core->cyc;
    qempc_core_record_t *rec = &core->rec;
    size_t n = 0u;
    uint32_t i;

    /* step 4: actuate (the ValveCommand went out before) */
    core->counters.send_errors += send_errors;
    if (!sent) {
        core->counters.send_failures = qempc_inc32(core->counters.send_failures);
    } else {
        core->counters.frames_sent = qempc_inc32(core->counters.frames_sent);
    }
    qempc_sender_command(&sup->sender, sent, send_errors);
    qempc_sup_actuate(sup, c, sent, core->deadline_check != 0u, latency);
    if (qempc_sender_status(&sup->sender, sup->p, (uint32_t)c->mode, (uint32_t)c->faults, c->leaf, compute,
                            sup->counters.deadline_misses, false, &core->page)) {
        n = send_pages(core, tx, max_tx);
        core->counters.frames_sent += (uint32_t)n;
    }
    core->counters.status_skipped = sup->sender.status_skipped;
    core->last_faults = c->faults;
    core->last_u = c->u;
    /* step 5: the record */
    rec->now = c->now;
    rec->t = c->now - core->t0;
    rec->y = c->y;
    rec->e = c->e;
    rec->v = c->v;
    rec->p_a = c->p_a;
    rec->p_b = c->p_b;
    rec->r = c->r;
    rec->r_n = c->r_n;
    for (i = 0u; i < QEMPC_SUP_MAX_X; i++) {
        rec->xt[i] = c->xt[i];
    }
    rec->n_xt = (c->has_state != 0u) ? c->n_xt : 0u;
    rec->compute = compute;
    rec->latency = latency;
    rec->leaf = c->leaf;
    rec->depth = c->depth;
    rec->u = c->u;
    rec->lost = c->lost;
    rec->faults = c->faults;
    rec->mode = c->mode;
    rec->triggered = c->triggered;
    rec->clamped = c->clamped;
    rec->feasible = c->feasible;
    rec->miss = c->miss;
    core->counters.cycles = qempc_inc32(core->counters.cycles);
    /* the schedule: TriggeredLoop._triggered_cycle / _watchdog_cycle */
    if (c->triggered != 0u) {
        core->counters.triggered_cycles = qempc_inc32(core->counters.triggered_cycles);
    } else {
        core->counters.watchdog_cycles = qempc_inc32(core->counters.watchdog_cycles);
    }
    qempc_schedule_advance(&core->sched, c->triggered != 0u, c->now);
    core->in_cycle = 0u;
    return n;
}

size_t qempc_core_cycle(qempc_core_t *core, double now, bool triggered, double compute, qempc_frame_t *tx,
                        size_t max_tx)
{
    qempc_frame_t scratch;
    if (max_tx == 0u) { /* nowhere to put the ValveCommand: a failed send */
        qempc_core_decide(core, now, triggered, &scratch);
        (void)qempc_core_actuate(core, false, 1u, CORE_NAN, compute, &scratch, 0u);
        return 0u;
    }
    qempc_core_decide(core, now, triggered, &tx[0]);
    return 1u + qempc_core_actuate(core, true, 0u, CORE_NAN, compute, &tx[1], max_tx - 1u);
}

/* ------------------------------------------------------------------ shutdown (TriggeredLoop.close) */
size_t qempc_core_close(qempc_core_t *core, qempc_frame_t *tx, size_t max_tx)
{
    qempc_sup_t *sup = &core->sup;
    size_t n = 0u;
    if (!qempc_schedule_close(&core->sched)) {
        return 0u;
    }
    if (max_tx == 0u) {
        return 0u;
    }
    pack_valve(core, (int32_t)sup->p->failsafe_valve, &tx[0]);
    n = 1u;
    qempc_sender_command(&sup->sender, true, 0u);
    if (qempc_sender_status(&sup->sender, sup->p, (uint32_t)QEMPC_MODE_STOPPED, (uint32_t)core->last_faults, -1,
                            0.0, sup->counters.deadline_misses, true, &core->page)) {
        n += send_pages(core, &tx[1], max_tx - 1u);
    }
    core->counters.frames_sent += (uint32_t)n;
    return n;
}
