/* The schedule of a frame-triggered loop: runtime/schedule.py TriggeredLoop (see qempc_schedule.h). */
#include "qempc_schedule.h"

#include <math.h>

void qempc_schedule_init(qempc_schedule_t *s, double ts, double grace)
{
    uint32_t i;
    s->ts = ts;
    s->grace = grace;
    s->deadline = (double)NAN;
    s->trigger_rx = (double)NAN;
    s->started = 0u;
    s->closed = 0u;
    for (i = 0u; i < 6u; i++) {
        s->reserved[i] = 0u;
    }
}

void qempc_schedule_start(qempc_schedule_t *s, double now)
{
    if (s->started == 0u) {
        s->started = 1u;
        s->deadline = now + s->ts + s->grace;
    }
}

void qempc_schedule_trigger(qempc_schedule_t *s, double now) { s->trigger_rx = now; }

int qempc_schedule_due(qempc_schedule_t *s, double now, bool trigger_new)
{
    int due = QEMPC_SCHEDULE_NONE;
    if (s->closed == 0u) {
        qempc_schedule_start(s, now);
        if (trigger_new) {
            due = QEMPC_SCHEDULE_TRIGGERED;
        } else if (now >= (s->deadline - 1e-12)) {
            due = QEMPC_SCHEDULE_WATCHDOG;
        } else {
            due = QEMPC_SCHEDULE_NONE;
        }
    }
    return due;
}

void qempc_schedule_advance(qempc_schedule_t *s, bool triggered, double now)
{
    if (triggered) {
        s->deadline = s->trigger_rx + s->ts + s->grace;
    } else {
        s->deadline += s->ts;
        if (s->deadline <= now) {
            s->deadline = now + s->ts;
        }
    }
}

bool qempc_schedule_close(qempc_schedule_t *s)
{
    bool first = s->closed == 0u;
    s->closed = 1u;
    return first;
}
