/*
 * qempc_sup.h - the clutch runtime's supervision and decision logic in C99 (issue 23).
 *
 * One control cycle of runtime/loop.py (ControlLoop.cycle) without the codec
 * (qempc_rx.c, qempc_e2e.c), the estimator / predictor (their outputs are inputs here)
 * and the tree lookup (qempc-partition export-c: its decision is an input here):
 *
 *   runtime/watchdog.py     MessageWatchdog, RejectionWatch, E2EWatch
 *   runtime/plausibility.py PlausibilityCheck
 *   runtime/reference.py    ReferenceSupervisor
 *   runtime/state.py        FrameStore, StateBuilder, PreviewInput, resolve, DecisionPipeline
 *   runtime/recovery.py     Recovery
 *   runtime/sender.py       the status-page contents and the skip / back-off rule
 *   runtime/loop.py         the mode and fault-bit logic of steps 1-4
 *
 * Every function does the same IEEE double operations in the same order as the Python
 * (build with -ffp-contract=off). All state is in caller-owned structs; no dynamic memory,
 * no I/O; only math.h. The constants come from the generated qempc_sup_params.c
 * (ecu/qempc_gen_sup.py, from configs/runtime.toml, the problem file and the DBC).
 *
 * The order of one cycle (what ControlLoop.cycle does), for the integrator:
 *
 *   per accepted frame (qempc_decode):  qempc_sup_frame(sup, QEMPC_SUP_<MSG>, v0, v1, lost, now)
 *   per cycle at loop time now:
 *     qempc_check(dec, m) for position, pressure, reference (and preview)   -- the codec
 *     qempc_sup_read_inputs(sup, &cyc, now, triggered, dec.rejections, seq)  -- seq[i]:
 *         qempc_sup_sequence_errors(&dec.rx[position / pressure / reference])
 *     if (cyc.usable && cyc.triggered) {
 *         valid = estimator valid; cyc.v = estimator update(cyc.y, cyc.p_a, cyc.p_b, cyc.steps)
 *         qempc_sup_estimated(sup, &cyc, valid, cyc.v, est velocity, est resets, est disturbance,
 *                             predict_pa or NULL, ctx)
 *     } else if (cyc.usable && estimator valid) {
 *         n = qempc_sup_coast(sup, &cyc); (cyc.y, cyc.v) = estimator extrapolate(n)
 *     }
 *     if (qempc_sup_state_due(&cyc)) {   -- then, with delay compensation:
 *         (yp, vp, pp) = predictor(cyc.y, cyc.v, cyc.p_a, sup->u_in_flight)
 *         qempc_sup_build_state(sup, &cyc, predicted, yp, vp, pp)        -- cyc.xt, cyc.ood
 *     }
 *     if (cyc.has_state) {
 *         if (qempc_sup_controller_reset_due(sup)) controller reset
 *         d = tree lookup (cyc.xt)                     (d.failed: the controller failed)
 *         qempc_sup_decide(sup, &cyc, &d)
 *     } else {
 *         qempc_sup_decide(sup, &cyc, NULL)            -- failsafe; cyc.invalidate_estimator
 *     }
 *     send ValveCommand cyc.u (with retries);  qempc_sender_command(&sup->sender, sent, errors)
 *     qempc_sup_actuate(sup, &cyc, sent, deadline_check, latency)
 *     if (qempc_sender_status(&sup->sender, p, cyc.mode, cyc.faults, cyc.leaf, compute,
 *                             sup->counters.deadline_misses, false, &page)) {
 *         send both ControllerStatus pages of page; on the first failure
 *         qempc_sender_status_failed(&sup->sender, p, &page) and stop, else
 *         qempc_sender_status_sent(&sup->sender)
 *     }
 */
#ifndef QEMPC_SUP_H
#define QEMPC_SUP_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "qempc_e2e.h"
#include "qempc_sup_params.h" /* generated: QEMPC_FAULT_*, QEMPC_MODE_*, QEMPC_VALVE_*, params */

#ifdef __cplusplus
extern "C" {
#endif

/* The messages of the store (QEMPC_SUP_N_SUPERVISED first: the watchdog's). */
#define QEMPC_SUP_POSITION 0u
#define QEMPC_SUP_PRESSURE 1u
#define QEMPC_SUP_REFERENCE 2u
#define QEMPC_SUP_PREVIEW 3u
#define QEMPC_SUP_N_INPUTS 4u
#define QEMPC_SUP_N_SUPERVISED 3u
#define QEMPC_SUP_MAX_X 5u

/* The plausibility checks (runtime.plausibility.CHECKS), QEMPC_CHECK_NONE: plausible. */
#define QEMPC_CHECK_STROKE 0u
#define QEMPC_CHECK_RATE 1u
#define QEMPC_CHECK_PRESSURE 2u
#define QEMPC_CHECK_STUCK 3u
#define QEMPC_CHECK_MODEL 4u
#define QEMPC_N_CHECKS 5u
#define QEMPC_CHECK_NONE 0xFFu

/* The reference outcomes (runtime.reference.REFERENCE_CHECKS), QEMPC_REF_NONE: plausible, not capped. */
#define QEMPC_REF_RANGE 0u
#define QEMPC_REF_RATE 1u
#define QEMPC_REF_CAPPED 2u
#define QEMPC_REF_CAPPED_PREVIEW 3u
#define QEMPC_N_REF_OUTCOMES 4u
#define QEMPC_REF_NONE 0xFFu

/* The preview fallbacks (runtime.state.PREVIEW_FALLBACKS), QEMPC_PREVIEW_USED: none. */
#define QEMPC_PREVIEW_MISSING 0u
#define QEMPC_PREVIEW_STALE 1u
#define QEMPC_PREVIEW_IMPLAUSIBLE 2u
#define QEMPC_PREVIEW_HORIZON 3u
#define QEMPC_N_PREVIEW_FALLBACKS 4u
#define QEMPC_PREVIEW_USED 0xFEu
#define QEMPC_PREVIEW_START 0xFFu

/* The constants of one configuration (generated into qempc_sup_params.c). */
struct qempc_sup_params {
    double ts;                                     /* [problem] Ts */
    double wd_limit[QEMPC_SUP_N_SUPERVISED];       /* (n + grace) x cycle time + 1e-9 [s] */
    /* PreviewInput */
    double preview_limit;                          /* [s] */
    double preview_horizon;                        /* preview_samples x Ts [s] */
    double preview_tolerance;                      /* half the PreviewHorizon resolution [s] */
    double preview_r_lo; /* DBC range of Reference [m] */
    double preview_r_hi;
    /* PlausibilityCheck */
    double pl_y_lo; /* stroke +- stroke_margin [m] */
    double pl_y_hi;
    double pl_stuck_lo; /* y_stop_min + stop_band, y_stop_max - stop_band */
    double pl_stuck_hi;
    double pl_p_lo; /* p_min, P_S + p_margin [Pa] */
    double pl_p_hi;
    double pl_v_max;                               /* max_velocity [m/s] */
    double pl_mass;                                /* [plant] M [kg] */
    double pl_model_allowance;
    double pl_model_threshold;
    double pl_model_p_allowance;
    double pl_model_p_threshold;
    double pl_model_latch;
    /* ReferenceSupervisor */
    double ref_lo; /* plausible range [m] */
    double ref_hi;
    double ref_max_rate;
    double ref_min_step_interval;
    double cap_lo; /* [y_min, y_max - y_max_margin] [m] */
    double cap_hi;
    /* StateBuilder, Recovery */
    double e_sat;
    double domain_margin;
    double y_min;
    double y_max;
    double recovery_margin;
    double reaction_deadline;                      /* [loop] reaction_deadline [s] */
    uint32_t pl_stuck_cycles;
    uint32_t resume_cycles;                        /* [failsafe] resume_cycles */
    uint32_t max_skip_cycles;                      /* [send] max_skip_cycles */
    uint16_t timeout_bit[QEMPC_SUP_N_SUPERVISED];
    uint16_t reject_bit[QEMPC_SUP_N_RX_RESULTS];   /* per qempc_rx_result_t */
    int16_t failsafe_valve;
    int16_t hold;
    int16_t no_move;
    int16_t ood_action; /* a valve, QEMPC_ACTION_LEAF or _CLAMP */
    int16_t infeasible_action;
    int16_t rec_above;
    int16_t rec_below;
    int16_t rec_instead_of_below;
    uint8_t has_preview;                           /* [problem] preview != "none" */
    uint8_t pl_enabled;
    uint8_t pl_model_check;
    uint8_t pl_model_pressure;
    uint8_t ref_enabled;
    uint8_t ref_cap;
    uint8_t recovery_enabled;
    uint8_t coast_allowed;                         /* [watchdog] ClutchPosition > 0 */
    uint8_t status_enabled;                        /* [loop] status */
    uint8_t reserved[7];
};

/* FrameStore: the latest valid value(s) of each message and its receive time. */
typedef struct {
    double value[QEMPC_SUP_N_INPUTS][2];  /* position: y; pressure: p_A, p_B; reference: r;
                                             preview: ReferenceAhead, PreviewHorizon */
    double rx_time[QEMPC_SUP_N_INPUTS];
    uint32_t updates[QEMPC_SUP_N_INPUTS];
    uint8_t has[QEMPC_SUP_N_INPUTS];
    uint8_t reserved[4];
} qempc_store_t;

void qempc_store_init(qempc_store_t *s);
void qempc_store_put(qempc_store_t *s, uint32_t msg, double v0, double v1, double now);
void qempc_store_drop(qempc_store_t *s, uint32_t msg);

/* MessageWatchdog */
typedef struct {
    uint32_t timeouts[QEMPC_SUP_N_SUPERVISED];
    uint8_t stale[QEMPC_SUP_N_SUPERVISED];
    uint8_t seen[QEMPC_SUP_N_SUPERVISED];
    uint8_t reserved[2];
} qempc_watchdog_t;

void qempc_watchdog_init(qempc_watchdog_t *w);
/* FaultBits of the stale messages at loop time now; a message that becomes stale is dropped. */
uint16_t qempc_watchdog_check(qempc_watchdog_t *w, const qempc_sup_params_t *p, qempc_store_t *s,
                              double now);

/* RejectionWatch over the decoder's rejection counters (qempc_decoder_t.rejections). */
typedef struct {
    uint32_t last[QEMPC_SUP_N_RX_RESULTS];
} qempc_rejection_watch_t;

void qempc_rejection_watch_init(qempc_rejection_watch_t *w, const uint32_t *rejections);
uint16_t qempc_rejection_watch_check(qempc_rejection_watch_t *w, const qempc_sup_params_t *p,
                                     const uint32_t *rejections);

/* E2EWatch: sequence errors (REPEATED + WRONG_SEQUENCE + SYNC outcomes) of the strict streams. */
typedef struct {
    uint32_t seen[QEMPC_SUP_N_SUPERVISED];
    uint32_t broken_cycles[QEMPC_SUP_N_SUPERVISED];
} qempc_e2e_watch_t;

uint32_t qempc_sup_sequence_errors(const qempc_e2e_rx_t *rx);
void qempc_e2e_watch_init(qempc_e2e_watch_t *w, const uint32_t *seq_errors);
/* Bit i set: stream i had a sequence error since the previous call. */
uint32_t qempc_e2e_watch_check(qempc_e2e_watch_t *w, const uint32_t *seq_errors);

/* The design model's two-stage prediction of p_A [Pa] for the pressure residual:
 * from (y0, v0, p0) with u0 over the valve delay, then with u over Ts - delay. */
typedef double (*qempc_predict_pa_fn)(void *ctx, double y0, double v0, double p0, int32_t u0, int32_t u);

/* PlausibilityCheck */
typedef struct {
    uint32_t counts[QEMPC_N_CHECKS];
    uint32_t reserved0;
    double y_ref;
    double t_ref;
    double cand_y;
    double cand_t;
    double y_last;
    double cusum;
    double residual_peak;
    double cusum_peak;
    double cusum_p;
    double cusum_p_peak;
    double pressure_peak;
    double prev_y;
    double prev_v;
    double prev_pa;
    double prev_now;
    double latched_until;
    double last_jump;
    double last_rate;
    int32_t steps;
    int32_t cand_steps;
    int32_t prev_u;
    uint32_t same;
    uint8_t has_y_ref;
    uint8_t has_cand;
    uint8_t has_y_last;
    uint8_t stuck;
    uint8_t has_prev;
    uint8_t last_position; /* QEMPC_CHECK_* */
    uint8_t last_pressure;
    uint8_t reserved;
} qempc_plaus_t;

void qempc_plaus_init(qempc_plaus_t *pl);
uint8_t qempc_plaus_position(qempc_plaus_t *pl, const qempc_sup_params_t *p, double y, double now,
                             int32_t steps, int32_t u_in_flight);
uint8_t qempc_plaus_pressure(qempc_plaus_t *pl, const qempc_sup_params_t *p, double p_a, double p_b);
/* Both streams (has_y false: no new position sample); SENSOR_IMPLAUSIBLE or 0. */
uint16_t qempc_plaus_check(qempc_plaus_t *pl, const qempc_sup_params_t *p, bool has_y, double y, double now,
                           int32_t steps, int32_t u_in_flight, double p_a, double p_b);
/* The model check; predict NULL: no pressure residual (Python: no predictor). */
uint8_t qempc_plaus_model(qempc_plaus_t *pl, const qempc_sup_params_t *p, double disturbance, double now,
                          bool jump, double y, double v, double p_a, int32_t steps, int32_t u_in_flight,
                          qempc_predict_pa_fn predict, void *ctx);
void qempc_plaus_forget_position(qempc_plaus_t *pl);

/* ReferenceSupervisor */
typedef struct {
    uint32_t counts[QEMPC_N_REF_OUTCOMES];
    double r_ref;
    double t_ref;
    double t_step;
    double cap_lo;
    double cap_hi;
    uint8_t has_r_ref; /* last: QEMPC_REF_* */
    uint8_t bad;
    uint8_t has_cap;
    uint8_t last;
    uint8_t reserved[4];
} qempc_reference_t;

/* domain: the controller's box (dom_lo[3], dom_hi[3]: r), NULL: none. Returns false when the
 * cap leaves no range (Python: RuntimeConfigError). */
bool qempc_reference_init(qempc_reference_t *rs, const qempc_sup_params_t *p, const double *dom_lo,
                          const double *dom_hi);
/* r used into *r_used, fault bits returned, *plausible. */
uint16_t qempc_reference_check(qempc_reference_t *rs, const qempc_sup_params_t *p, double r, double now,
                               double *r_used, bool *plausible);
double qempc_reference_limit(const qempc_reference_t *rs, double r);
uint16_t qempc_reference_preview(qempc_reference_t *rs, double r_n, double *r_n_used);

/* StateBuilder */
typedef struct {
    double outer_lo[QEMPC_SUP_MAX_X];
    double outer_hi[QEMPC_SUP_MAX_X];
    uint8_t has_domain;
    uint8_t n;
    uint8_t reserved[6];
} qempc_state_builder_t;

/* domain of n (4 or 5) entries, or NULL: never out of domain. */
void qempc_state_builder_init(qempc_state_builder_t *b, const qempc_sup_params_t *p, const double *dom_lo,
                              const double *dom_hi, uint8_t n);
/* x~ into xt (4 entries, 5 with has_r_n); returns out of domain; *n_xt the entries. */
bool qempc_state_build(const qempc_state_builder_t *b, const qempc_sup_params_t *p, double y, double v,
                       double p_a, double r, bool has_r_n, double r_n, double *xt, uint8_t *n_xt);

/* PreviewInput */
typedef struct {
    uint32_t fallbacks[QEMPC_N_PREVIEW_FALLBACKS];
    uint32_t previewed;
    uint8_t last;                                 /* QEMPC_PREVIEW_*, START before the first */
    uint8_t reserved[3];
} qempc_preview_t;

void qempc_preview_init(qempc_preview_t *pv);
/* r_N for the cycle's reference r; *fell_back. */
double qempc_preview_value(qempc_preview_t *pv, const qempc_sup_params_t *p, const qempc_store_t *s,
                           double now, double r, bool *fell_back);

/* A controller decision (runtime.controllers.Decision), the input of the pipeline. */
typedef struct {
    int32_t u;
    int32_t leaf;                                 /* -1: none */
    int32_t depth;
    uint8_t clamped;
    uint8_t feasible;
    uint8_t boundary;
    uint8_t failed;                               /* the controller failed (Python: it raised) */
} qempc_decision_t;

/* (valve command, mode, fault bits) */
typedef struct {
    int32_t u;
    uint16_t faults;
    uint8_t mode;
    uint8_t reserved;
} qempc_choice_t;

/* resolve() of runtime.state */
void qempc_resolve(const qempc_sup_params_t *p, const qempc_decision_t *d, bool out_of_domain,
                   qempc_choice_t *out);

/* Recovery */
typedef struct {
    uint32_t cycles;
    uint32_t vent_cycles;
    uint32_t fill_cycles;
    uint32_t no_fill_cycles;
} qempc_recovery_t;

void qempc_recovery_init(qempc_recovery_t *rc);
void qempc_recovery_apply(qempc_recovery_t *rc, const qempc_sup_params_t *p, double y, bool off_nominal,
                          qempc_choice_t *c);

/* DecisionPipeline */
typedef struct {
    qempc_recovery_t recovery;
    uint32_t resume;
    uint32_t controller_errors;
    uint8_t in_failsafe;
    uint8_t ever_ran;
    uint8_t reserved[2];
} qempc_pipeline_t;

void qempc_pipeline_init(qempc_pipeline_t *pp, const qempc_sup_params_t *p);
/* The controller is to be reset before this cycle's decision. */
bool qempc_pipeline_reset_due(const qempc_pipeline_t *pp, const qempc_sup_params_t *p);
void qempc_pipeline_decide(qempc_pipeline_t *pp, const qempc_sup_params_t *p, const qempc_decision_t *d,
                           bool out_of_domain, double y_measured, qempc_choice_t *out);
/* No usable state: failsafe valve and mode into out; returns whether a failsafe period starts. */
bool qempc_pipeline_fail_safe(qempc_pipeline_t *pp, const qempc_sup_params_t *p, qempc_choice_t *out);
void qempc_pipeline_settle_again(qempc_pipeline_t *pp, const qempc_sup_params_t *p);

/* Sender: the status pages and the skip / back-off rule (runtime.sender.Sender). */
typedef struct {
    uint32_t mode;
    uint32_t fault_bits;
    uint32_t leaf_index;                          /* LeafIndex raw (QEMPC_NO_LEAF_RAW: none) */
    uint32_t deadline_misses;                     /* at most 65535 */
    double compute_time;                          /* [s], within [0, 0.065535] */
} qempc_status_page_t;

typedef struct {
    uint32_t status_skip;
    uint32_t status_backoff;
    uint32_t status_skipped;
    uint16_t pending_faults;
    uint8_t failed;                               /* a send failed since the last take_failure */
    uint8_t valve_clean;                          /* the latest ValveCommand went out at its first attempt */
} qempc_sender_t;

void qempc_sender_init(qempc_sender_t *s);
/* The ValveCommand send's outcome: sent (at some attempt) and the send errors it had. */
void qempc_sender_command(qempc_sender_t *s, bool sent, uint32_t errors);
bool qempc_sender_take_failure(qempc_sender_t *s);
/* true: send the pages of *page now (false: skipped or status off). */
bool qempc_sender_status(qempc_sender_t *s, const qempc_sup_params_t *p, uint32_t mode, uint32_t faults,
                         int32_t leaf, double compute, uint32_t deadline_misses, bool final,
                         qempc_status_page_t *page);
void qempc_sender_status_failed(qempc_sender_t *s, const qempc_sup_params_t *p, const qempc_status_page_t *page);
void qempc_sender_status_sent(qempc_sender_t *s);

/* The loop's counters that this logic keeps (runtime.loop.LoopCounters). */
typedef struct {
    uint32_t sequence_failsafe_cycles;
    uint32_t implausible_cycles;
    uint32_t reference_implausible_cycles;
    uint32_t reference_capped_cycles;
    uint32_t preview_fallback_cycles;
    uint32_t coasting_cycles;
    uint32_t failsafe_cycles;
    uint32_t deadline_misses;
    uint32_t estimator_resets;
    uint32_t superseded_position_frames;
    uint32_t lost_position_frames;
} qempc_sup_counters_t;

/* The whole supervision of the clutch loop. */
typedef struct {
    const qempc_sup_params_t *p;
    qempc_store_t store;
    qempc_watchdog_t watchdog;
    qempc_rejection_watch_t rejects;
    qempc_e2e_watch_t e2e;
    qempc_plaus_t plaus;
    qempc_reference_t reference;
    qempc_preview_t preview;
    qempc_state_builder_t builder;
    qempc_pipeline_t pipeline;
    qempc_sender_t sender;
    qempc_sup_counters_t counters;
    int32_t pos_steps;
    int32_t pos_lost;
    int32_t u_in_flight;                          /* the last ValveCommand sent */
    uint32_t coast_steps;
    uint32_t est_resets_seen;
    uint8_t trigger_new;
    uint8_t reserved[3];
} qempc_sup_t;

/* What one cycle read, built and decided (runtime.loop._Cycle); NaN where not available. */
typedef struct {
    double now;
    double y;
    double e;
    double v;
    double p_a;
    double p_b;
    double r;
    double r_n;
    double xt[QEMPC_SUP_MAX_X];
    int32_t steps;
    int32_t lost;
    int32_t u;
    int32_t leaf;
    int32_t depth;
    uint16_t faults;
    uint8_t triggered;
    uint8_t usable;
    uint8_t has_state;
    uint8_t ood;
    uint8_t n_xt;
    uint8_t mode;
    uint8_t clamped;
    uint8_t feasible;
    uint8_t miss;
    uint8_t invalidate_estimator;                 /* the estimator is to be invalidated (failsafe) */
    uint8_t state_ok;                             /* estimated or coasted (set by step 2) */
    uint8_t reserved[7];
} qempc_cycle_t;

/* dom_lo/dom_hi: the controller's domain of n_dom entries (4, 5 with preview) or NULL;
 * rejections / seq_errors: the counters at start (NULL: zeros). false: no reference range. */
bool qempc_sup_init(qempc_sup_t *sup, const qempc_sup_params_t *p, const double *dom_lo, const double *dom_hi,
                    uint8_t n_dom, const uint32_t *rejections, const uint32_t *seq_errors);
/* An accepted frame of msg (QEMPC_SUP_*; other messages: ignore) with its values, lost frames. */
void qempc_sup_frame(qempc_sup_t *sup, uint32_t msg, double v0, double v1, uint32_t lost, double now);
/* Step 1: fault bits, sequence errors, measurements, plausibility, reference (and r_N). */
void qempc_sup_read_inputs(qempc_sup_t *sup, qempc_cycle_t *c, double now, bool triggered,
                           const uint32_t *rejections, const uint32_t *seq_errors, bool log_fault);
/* Step 2, triggered: after the estimator's update (was_valid: before it; v: the velocity for x~;
 * est_velocity, resets, disturbance: the estimator's). Returns whether the cycle stays usable. */
bool qempc_sup_estimated(qempc_sup_t *sup, qempc_cycle_t *c, bool was_valid, double v, double est_velocity,
                         uint32_t resets, double disturbance, qempc_predict_pa_fn predict, void *ctx);
/* Step 2, not triggered, estimator valid: the coasting steps to extrapolate over. */
uint32_t qempc_sup_coast(qempc_sup_t *sup, qempc_cycle_t *c);
/* Whether build_state is to be called (a usable cycle, estimated or coasted, y not NaN): then
 * call the predictor (with delay compensation) and qempc_sup_build_state. */
bool qempc_sup_state_due(const qempc_cycle_t *c);
/* Step 2: x~ (of the predicted state if predicted); false: no state (y NaN). */
bool qempc_sup_build_state(qempc_sup_t *sup, qempc_cycle_t *c, bool predicted, double y_pred, double v_pred,
                           double p_a_pred);
bool qempc_sup_controller_reset_due(const qempc_sup_t *sup);
/* Step 3: d NULL (or !c->has_state): the failsafe. */
void qempc_sup_decide(qempc_sup_t *sup, qempc_cycle_t *c, const qempc_decision_t *d);
/* Step 4 (after the ValveCommand send and qempc_sender_command): SEND_ERROR, DEADLINE_MISS. */
void qempc_sup_actuate(qempc_sup_t *sup, qempc_cycle_t *c, bool sent, bool deadline_check, double latency);

#ifdef __cplusplus
}
#endif

#endif /* QEMPC_SUP_H */
