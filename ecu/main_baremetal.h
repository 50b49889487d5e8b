/*
 * main_baremetal.h - the per-call wrapper of the C controller core for a bare-metal firmware
 * (ecu/main_baremetal.c). One static qempc_core_t; no I/O, no heap.
 */
#ifndef QEMPC_MAIN_BAREMETAL_H
#define QEMPC_MAIN_BAREMETAL_H

#include <stdbool.h>
#include <stddef.h>

#include "qempc_core.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Reset the core (once at boot); false: the configuration is unusable (failsafe valve only).
 * Turns the reaction-deadline check off: qempc_step has no send timestamps. */
bool qempc_step_init(void);

/* The frames rx[0..n_rx) received at time now [s, a monotonic clock], then the cycle if one is due;
 * the frames to send into tx[0..return) (max_tx >= QEMPC_CORE_MAX_TX), in order. compute: the
 * ComputeTime [s] to report (the previous cycle's, measured by the caller; 0 if not measured). */
size_t qempc_step(double now, const qempc_frame_t *rx, size_t n_rx, double compute, qempc_frame_t *tx,
                  size_t max_tx);

/* At shutdown: the failsafe ValveCommand and the final STOPPED status. */
size_t qempc_step_close(qempc_frame_t *tx, size_t max_tx);

/* The core itself (its record and counters). */
qempc_core_t *qempc_step_core(void);

#ifdef __cplusplus
}
#endif

#endif /* QEMPC_MAIN_BAREMETAL_H */
