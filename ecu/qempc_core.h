/*
 * qempc_core.h - the whole clutch controller in C99, one entry per cycle (issue 23).
 *
 * runtime/loop.py ControlLoop (with the schedule of runtime/schedule.py TriggeredLoop and the
 * sender of runtime/sender.py) in C: decoder and E2E receiver (qempc_rx.c), estimator
 * (qempc_est.c), valve-delay predictor of the configured scheme (qempc_pred.c), supervision and
 * decision pipeline (qempc_sup.c), the tree lookup (qempc-partition export-c, prefix qempc_tree)
 * and the transmit side (cantools' pack functions + qempc_protect). The constants are generated
 * into one build directory by ecu/qempc_gen_core.py (qempc_core_params.h/.c and the generators it
 * runs). Every state is in the caller-owned qempc_core_t; static memory only, no I/O, no
 * malloc/free; only math.h (and memset/memcpy).
 *
 * One loop, driven like TriggeredLoop.service(now) (lockstep) or TriggeredLoop.run (real time):
 *
 *   static qempc_core_t core;
 *   qempc_core_init(&core);                         -- once (resets everything)
 *   qempc_core_start(&core, now);                   -- arm the deadline watchdog (idempotent)
 *   per received frame:  (void)qempc_core_receive(&core, &rx, now);   -- true: a new trigger
 *   then:  switch (qempc_core_due(&core, now)) {    -- starts the core if it was not started
 *          case QEMPC_CORE_TRIGGERED: n = qempc_core_cycle(&core, now, true, compute, tx, 3); break;
 *          case QEMPC_CORE_WATCHDOG:  n = qempc_core_cycle(&core, now, false, compute, tx, 3); break;
 *          default: n = 0; }                        -- send tx[0..n) in order
 *   a real-time main blocks in its receive until qempc_core_deadline(&core) at most;
 *   at the end: n = qempc_core_close(&core, tx, 3); -- failsafe ValveCommand + final STOPPED status
 *
 * qempc_core_cycle assumes every frame it returns is sent at the first attempt (lockstep, the
 * replay). A main whose sends can fail uses the two halves instead (exactly what cycle does):
 *
 *   qempc_core_decide(&core, now, triggered, &tx[0]);      -- steps 1-3: the ValveCommand frame
 *   ... send tx[0] (with the [send] retries: QEMPC_CORE_SEND_RETRIES) ...
 *   n = qempc_core_actuate(&core, sent, send_errors, latency, compute, &tx[1], 2);  -- step 4:
 *        the ControllerStatus pages to send now (0 while the status backs off, or 2)
 *   ... send them in order; if page k (0 or 1) failed: qempc_core_status_result(&core, k) ...
 *
 * compute: the ComputeTime [s] of status page 1 (steps 1-3 as the caller measured them; the core
 * reads no clock). latency: ValveCommand sent minus the trigger frame's receive time [s] (NaN: not
 * measured; only used with the deadline check, see qempc_core_set_deadline_check).
 */
#ifndef QEMPC_CORE_H
#define QEMPC_CORE_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "qempc_core_params.h" /* generated: QEMPC_CORE_* configuration constants */
#include "qempc_est.h"
#include "qempc_pred.h"
#include "qempc_rx.h"
#include "qempc_schedule.h"
#include "qempc_sup.h"

#ifdef __cplusplus
extern "C" {
#endif

/* A CAN frame as the core receives and sends it (qempc_rx.h). */
typedef qempc_can_frame_t qempc_frame_t;

/* Frames of one cycle (and of close): ValveCommand, ControllerStatus page 0, page 1. */
#define QEMPC_CORE_MAX_TX 3u

/* qempc_core_due */
#define QEMPC_CORE_NONE QEMPC_SCHEDULE_NONE
#define QEMPC_CORE_TRIGGERED QEMPC_SCHEDULE_TRIGGERED
#define QEMPC_CORE_WATCHDOG QEMPC_SCHEDULE_WATCHDOG

/* The loop's counters that the core keeps (runtime.loop.LoopCounters; the supervision's own
 * are in core.sup.counters). */
typedef struct {
    uint32_t cycles;
    uint32_t triggered_cycles;
    uint32_t watchdog_cycles;
    uint32_t frames_received;
    uint32_t error_frames;
    uint32_t send_errors;
    uint32_t send_failures;
    uint32_t status_skipped;
    uint32_t controller_errors;
    uint32_t frames_sent;
} qempc_core_counters_t;

/* The record of the last cycle (runtime.cyclelog.CycleRow; NaN where not available). */
typedef struct {
    double t;              /* now - now of the first cycle [s] */
    double now;            /* loop time of the cycle [s] */
    double y;              /* measured (or, coasting, extrapolated) position [m] */
    double e;
    double v;
    double p_a;
    double p_b;
    double r;
    double r_n;            /* preview problems only */
    double y_pred;         /* the state the controller saw (with delay compensation) */
    double e_pred;
    double v_pred;
    double p_a_pred;
    double xt[QEMPC_SUP_MAX_X];
    double compute;        /* [s], as given */
    double latency;        /* [s], as given (NaN) */
    int32_t leaf;          /* -1: none */
    int32_t depth;
    int32_t u;
    int32_t lost;
    uint16_t faults;
    uint8_t mode;
    uint8_t triggered;
    uint8_t clamped;
    uint8_t feasible;
    uint8_t miss;
    uint8_t n_xt;          /* entries of xt (0: no state) */
} qempc_core_record_t;

/* The whole controller (caller-owned; set up with qempc_core_init). The members are ordered by
 * alignment (no implicit padding). */
typedef struct {
    qempc_est_t est;
    qempc_pred_t pred;          /* the delay compensation (and the model check's pressure model) */
    qempc_sup_t sup;
    qempc_cycle_t cyc;          /* the current / last cycle */
    qempc_core_record_t rec;    /* the last cycle's record */
    qempc_status_page_t page;   /* the status pages last returned */
    qempc_schedule_t sched;     /* trigger, deadline watchdog, start and close (TriggeredLoop) */
    double t0;                  /* now of the first cycle [s] */
    qempc_decoder_t dec;
    qempc_core_counters_t counters;
    uint32_t prev_backoff;      /* the sender's back-off before the last status pages */
    int32_t last_u;             /* the last cycle's valve command */
    uint16_t last_faults;       /* fault bits of the last cycle (for the final status) */
    qempc_encoder_t enc;
    uint8_t synced;             /* the trigger sample's ClutchPressure arrived */
    uint8_t has_t0;
    uint8_t deadline_check;     /* count latencies above reaction_deadline as misses (default 1) */
    uint8_t log_fault;          /* the caller's logs are failing: LOG_WRITE_ERROR (default 0) */
    uint8_t in_cycle;           /* between qempc_core_decide and qempc_core_actuate */
    uint8_t ok;                 /* init succeeded */
    uint8_t page_pending;       /* the last status pages may still be reported failed */
    uint8_t reserved[16];
} qempc_core_t;

/* Everything in its initial state (ControlLoop.__init__). false: the configuration is unusable
 * (the reference cap leaves no range); the core then only sends the failsafe valve. */
bool qempc_core_init(qempc_core_t *core);

/* Count reaction latencies above [loop] reaction_deadline as deadline misses (default true; the
 * lockstep HIL runs false). */
void qempc_core_set_deadline_check(qempc_core_t *core, bool on);

/* LOG_WRITE_ERROR in every cycle while on (ControlLoop.log_fault). */
void qempc_core_set_log_fault(qempc_core_t *core, bool on);

/* Arm the deadline watchdog at now + Ts + trigger_grace x Ts (idempotent; TriggeredLoop.start). */
void qempc_core_start(qempc_core_t *core, double now);

/* One received frame at loop time now (ControlLoop._handle): decoded into the store; true if it
 * is a new valid trigger frame (ClutchPosition). Frames of the core's own ids are decoded too
 * (as the Python does with a bus that echoes them). */
bool qempc_core_receive(qempc_core_t *core, const qempc_frame_t *rx, double now);

/* Whether a cycle is due at now after the frames were received (TriggeredLoop.service):
 * QEMPC_CORE_TRIGGERED (a new trigger frame since the last cycle), QEMPC_CORE_WATCHDOG (the
 * deadline has passed: now >= deadline - 1e-12) or QEMPC_CORE_NONE. Starts the core at now if it
 * was not started. */
int qempc_core_due(qempc_core_t *core, double now);

/* The trigger frame of the cycle has its sample's ClutchPressure (for a main's sync_wait). */
bool qempc_core_synced(const qempc_core_t *core);

/* One whole cycle at loop time now (ControlLoop.cycle); the frames to send into tx[0..return):
 * ValveCommand first, then the ControllerStatus pages 0 and 1 (unless the status is off), packed
 * and protected (AliveCounter, Crc) as runtime/sender.py does. Needs max_tx >= 3 (else fewer are
 * returned: the ValveCommand always first). Advances the deadline as TriggeredLoop does. */
size_t qempc_core_cycle(qempc_core_t *core, double now, bool triggered, double compute, qempc_frame_t *tx,
                        size_t max_tx);

/* Steps 1-3 of a cycle: the ValveCommand frame of the decision into *cmd. */
void qempc_core_decide(qempc_core_t *core, double now, bool triggered, qempc_frame_t *cmd);

/* Step 4 after the ValveCommand send (sent: it went out at some attempt; send_errors: the failed
 * attempts): the status pages to send now into tx (0 or 2; at most max_tx). Ends the cycle. */
size_t qempc_core_actuate(qempc_core_t *core, bool sent, uint32_t send_errors, double latency, double compute,
                          qempc_frame_t *tx, size_t max_tx);

/* Only if a status page failed: pages [0, n_sent) went out, page n_sent failed. */
void qempc_core_status_result(qempc_core_t *core, size_t n_sent);

/* The schedule's next watchdog deadline [s] (absolute, loop time). */
double qempc_core_deadline(const qempc_core_t *core);

/* The last cycle's record. */
const qempc_core_record_t *qempc_core_record(const qempc_core_t *core);

/* The loop's counters. */
const qempc_core_counters_t *qempc_core_counters(const qempc_core_t *core);

/* Shutdown (TriggeredLoop.close): the failsafe ValveCommand and the final status (Mode STOPPED,
 * the last cycle's fault bits, no leaf, ComputeTime 0) into tx; idempotent (0 the second time). */
size_t qempc_core_close(qempc_core_t *core, qempc_frame_t *tx, size_t max_tx);

/* sizeof(qempc_core_t), for bindings. */
size_t qempc_core_size(void);

#ifdef __cplusplus
}
#endif

#endif /* QEMPC_CORE_H */
