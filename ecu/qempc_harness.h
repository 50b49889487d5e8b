/*
 * qempc_harness.h - batch driver of the receiver for differential tests (not part of the core).
 *
 * Input records (QEMPC_HARNESS_IN_SIZE bytes each, little-endian):
 *   [0] op: 0 frame, 1 check(message), 2 reset(message, 0xFF all), 3 protect(message)
 *   [1] flags (QEMPC_FRAME_*)  [2] dlc  [3] len  [4] message  [5..7] 0
 *   [8..11] arbitration id  [12..75] data
 * Output records (QEMPC_HARNESS_OUT_SIZE bytes each):
 *   [0] result (frame: qempc_rx_result_t; check: qempc_e2e_status_t; reset: 0;
 *       protect: the counter)  [1] message index (0xFF: none)
 *   [2] receiver status  [3] counter of an accepted frame (else 0xFF)  [4] lost
 *   [5] allowed delta  [6] sync_remaining  [7] last_counter (0xFF: none)
 *   [8..11] present mask  [12..15] 0  [16..79] 8 doubles: the values (protect: the
 *   protected payload in [16..23])
 * Fields [2], [4]..[7] are those of the message's receiver after the op (0 for none).
 */
#ifndef QEMPC_HARNESS_H
#define QEMPC_HARNESS_H

#include <stddef.h>
#include <stdint.h>

#include "qempc_rx.h"

#define QEMPC_HARNESS_IN_SIZE 76u
#define QEMPC_HARNESS_OUT_SIZE 80u
#define QEMPC_HARNESS_VALUES 8u

typedef struct {
    qempc_decoder_t dec;
    qempc_encoder_t enc;
    uint8_t reserved[4u - (QEMPC_N_MESSAGES % 4u)];
} qempc_harness_t;

size_t qempc_harness_size(void);
void qempc_harness_init(qempc_harness_t *h, uint8_t sync_frames, uint8_t max_no_new_or_repeated);
/* Number of uint32_t qempc_harness_counters writes. */
#define QEMPC_HARNESS_N_COUNTERS (1u + QEMPC_RX_N_RESULTS + QEMPC_N_MESSAGES * (1u + QEMPC_E2E_N_STATUS))

/* accepted, rejections[QEMPC_RX_N_RESULTS], lost[QEMPC_N_MESSAGES], then per message its
 * outcomes[QEMPC_E2E_N_STATUS]; returns QEMPC_HARNESS_N_COUNTERS. */
size_t qempc_harness_counters(const qempc_harness_t *h, uint32_t *out);
/* Runs n input records; returns the number of records written to out (n). */
size_t qempc_harness_run(qempc_harness_t *h, const uint8_t *in, size_t n, uint8_t *out);

#endif /* QEMPC_HARNESS_H */
