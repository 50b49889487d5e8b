/*
 * main_baremetal.c - the C controller core (qempc_core.h) on a bare-metal Cortex-M (issue 23):
 * what a user links into their own firmware.
 *
 * qempc_step() is the one call per CAN receive interrupt batch or timer tick: the frames received
 * since the last call (with the time now they were taken out of the CAN FIFO), then a cycle if one
 * is due (TriggeredLoop.service: a new ClutchPosition, or the watchdog deadline passed). It returns
 * the frames to send, in order (ValveCommand first, then the ControllerStatus pages). It assumes
 * every frame it returns is sent (qempc_core_cycle); a driver whose sends can fail uses
 * qempc_core_decide / qempc_core_actuate instead (see ecu/main_socketcan.c).
 *
 * With QEMPC_EXAMPLE_MAIN defined this file also has an example main() around three board hooks
 * (board_time, board_can_receive, board_can_send: weak stubs here, the user's CAN driver and timer
 * in a real firmware); ecu/cortexm/startup.c and ecu/cortexm/qempc.ld make it a complete image
 * (the flash / RAM / stack figures of ecu/qempc_mains.py are of that image).
 */
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "main_baremetal.h"

static qempc_core_t qempc_core;

qempc_core_t *qempc_step_core(void) { return &qempc_core; }

bool qempc_step_init(void)
{
    bool ok = qempc_core_init(&qempc_core);
    qempc_core_set_deadline_check(&qempc_core, false); /* no send timestamps here: see the header */
    return ok;
}

size_t qempc_step(double now, const qempc_frame_t *rx, size_t n_rx, double compute, qempc_frame_t *tx,
                  size_t max_tx)
{
    size_t i;
    size_t n = 0u;
    int due;
    for (i = 0u; i < n_rx; i++) {
        (void)qempc_core_receive(&qempc_core, &rx[i], now);
    }
    due = qempc_core_due(&qempc_core, now);
    if (due == QEMPC_CORE_TRIGGERED) {
        n = qempc_core_cycle(&qempc_core, now, true, compute, tx, max_tx);
    } else if (due == QEMPC_CORE_WATCHDOG) {
        n = qempc_core_cycle(&qempc_core, now, false, compute, tx, max_tx);
    } else {
        n = 0u;
    }
    return n;
}

size_t qempc_step_close(qempc_frame_t *tx, size_t max_tx) { return qempc_core_close(&qempc_core, tx, max_tx); }

#ifdef QEMPC_EXAMPLE_MAIN
/* ---------------------------------------------------------------- example firmware main */
#define QEMPC_RX_BATCH 8u

/* Board hooks (weak: replace them with the CAN driver and a free-running timer). */
__attribute__((weak)) double board_time(void);
__attribute__((weak)) bool board_can_receive(qempc_frame_t *f);
__attribute__((weak)) bool board_can_send(const qempc_frame_t *f);
__attribute__((weak)) bool board_stop(void);

static uint32_t board_ticks;
__attribute__((weak)) double board_time(void) { board_ticks++; return 1e-3 * (double)board_ticks; }
__attribute__((weak)) bool board_can_receive(qempc_frame_t *f) { (void)f; return false; }
__attribute__((weak)) bool board_can_send(const qempc_frame_t *f) { return f != NULL; }
__attribute__((weak)) bool board_stop(void) { return board_ticks > 100000u; }

int main(void);

int main(void)
{
    static qempc_frame_t rx[QEMPC_RX_BATCH];
    static qempc_frame_t tx[QEMPC_CORE_MAX_TX];
    size_t n;
    size_t k;
    (void)qempc_step_init();
    qempc_core_start(&qempc_core, board_time());
    while (!board_stop()) {
        size_t n_rx = 0u;
        while ((n_rx < QEMPC_RX_BATCH) && board_can_receive(&rx[n_rx])) {
            n_rx++;
        }
        n = qempc_step(board_time(), rx, n_rx, 0.0, tx, QEMPC_CORE_MAX_TX);
        for (k = 0u; k < n; k++) {
            (void)board_can_send(&tx[k]);
        }
    }
    n = qempc_step_close(tx, QEMPC_CORE_MAX_TX);
    for (k = 0u; k < n; k++) {
        (void)board_can_send(&tx[k]);
    }
    return 0;
}
#endif
