/* The schedule of a frame-triggered loop (runtime/schedule.py TriggeredLoop), shared by the clutch
 * core (qempc_core.c) and the contract-table core (qempc_sig.c).
 *
 * A cycle is due when a new trigger frame has arrived since the last cycle (TRIGGERED) or when the
 * watchdog's absolute deadline has passed (WATCHDOG). start() arms the deadline at now + Ts + grace;
 * after a triggered cycle the deadline is the trigger frame's receive time + Ts + grace, after a
 * watchdog cycle one Ts later (never in the past: then now + Ts). Hand-written, no contract
 * dependency, static memory only.
 */
#ifndef QEMPC_SCHEDULE_H
#define QEMPC_SCHEDULE_H

#include <stdbool.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define QEMPC_SCHEDULE_NONE 0
#define QEMPC_SCHEDULE_TRIGGERED 1
#define QEMPC_SCHEDULE_WATCHDOG 2

typedef struct {
    double ts;          /* [problem] Ts [s] */
    double grace;       /* [loop] trigger_grace x Ts [s] */
    double deadline;    /* the watchdog's absolute deadline [s] (NaN before start) */
    double trigger_rx;  /* receive time of the latest trigger frame [s] (NaN before one) */
    uint8_t started;
    uint8_t closed;
    uint8_t reserved[6];
} qempc_schedule_t;

/* Not started, not closed, no deadline, no trigger frame yet. */
void qempc_schedule_init(qempc_schedule_t *s, double ts, double grace);

/* Arm the deadline at now + Ts + grace (idempotent; TriggeredLoop.start). */
void qempc_schedule_start(qempc_schedule_t *s, double now);

/* A trigger frame was received at now (its time sets the next deadline after the cycle). */
void qempc_schedule_trigger(qempc_schedule_t *s, double now);

/* QEMPC_SCHEDULE_TRIGGERED (trigger_new), QEMPC_SCHEDULE_WATCHDOG (now >= deadline - 1e-12) or
 * QEMPC_SCHEDULE_NONE (also once closed); starts the schedule at now if it was not started. */
int qempc_schedule_due(qempc_schedule_t *s, double now, bool trigger_new);

/* After a cycle at now: the next deadline (TriggeredLoop._triggered_cycle / _watchdog_cycle). */
void qempc_schedule_advance(qempc_schedule_t *s, bool triggered, double now);

/* Close the schedule: true the first time (the caller then sends its shutdown frames). */
bool qempc_schedule_close(qempc_schedule_t *s);

#ifdef __cplusplus
}
#endif

#endif /* QEMPC_SCHEDULE_H */
