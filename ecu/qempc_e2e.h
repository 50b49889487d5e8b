/*
 * qempc_e2e.h - E2E protection of the qempc CAN contract (dbc/clutch.dbc), C99.
 *
 * CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected, check 0x4B for
 * "123456789") over the payload without the Crc byte, followed by the message's 16-bit
 * data id (E2EDataId), low byte then high byte; and the AUTOSAR E2E profile 1 style
 * receiver state machine of dbc/codec.py (E2EReceiver), decision for decision.
 *
 * No dynamic memory, no I/O: all state lives in the caller-owned qempc_e2e_rx_t.
 */
#ifndef QEMPC_E2E_H
#define QEMPC_E2E_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* The CRC polynomial; overridable at build time only to show that a test catches a wrong one. */
#ifndef QEMPC_CRC8_POLY
#define QEMPC_CRC8_POLY 0x1Du
#endif

#define QEMPC_E2E_COUNTER_MODULO 16u
/* last_counter of a receiver that has seen no frame since init/reset. */
#define QEMPC_E2E_NO_COUNTER 0xFFu
/* max_no_new_or_repeated value that switches profile 1's MaxNoNewOrRepeatedData off. */
#define QEMPC_E2E_MAX_NO_NEW_OFF 0xFFu

/* Same order as dbc.codec.E2EStatus. */
typedef enum {
    QEMPC_E2E_OK = 0,
    QEMPC_E2E_OK_SOME_LOST = 1,
    QEMPC_E2E_INITIAL = 2,
    QEMPC_E2E_REPEATED = 3,
    QEMPC_E2E_WRONG_SEQUENCE = 4,
    QEMPC_E2E_SYNC = 5,
    QEMPC_E2E_WRONG_CRC = 6,
    QEMPC_E2E_NO_NEW_DATA = 7
} qempc_e2e_status_t;

#define QEMPC_E2E_N_STATUS 8u

/* The receive state of one message (fields as in dbc.codec.E2EReceiver). */
typedef struct {
    uint32_t outcomes[QEMPC_E2E_N_STATUS]; /* count of every outcome (kept by reset) */
    uint8_t max_delta_counter;      /* 1..15 (E2EMaxDeltaCounter) */
    uint8_t sync_frames;            /* frames in sequence rejected after a wrong sequence */
    uint8_t max_no_new_or_repeated; /* 0..254, QEMPC_E2E_MAX_NO_NEW_OFF: off */
    uint8_t status;                 /* qempc_e2e_status_t of the latest frame or check */
    uint8_t last_counter;           /* QEMPC_E2E_NO_COUNTER: none yet */
    uint8_t sync_remaining;
    uint8_t missed;                 /* cycles without a new frame in sequence (<= 15) */
    uint8_t lost;                   /* frames lost before the latest one */
    uint8_t stale;                  /* REPEATED / NO_NEW_DATA outcomes since the last new frame */
    uint8_t fresh;                  /* a frame arrived since the last check */
    uint8_t advanced;               /* a frame with a valid CRC and a new counter since the last check */
    uint8_t reserved;
} qempc_e2e_rx_t;

/* CRC-8 SAE J1850 of len bytes (crc8_j1850 of dbc/codec.py). */
uint8_t qempc_crc8_j1850(const uint8_t *data, size_t len);

/* The contract CRC of a payload: all bytes but data[crc_byte], then data_id low, high. */
uint8_t qempc_e2e_crc(const uint8_t *data, size_t len, size_t crc_byte, uint16_t data_id);

/* A receiver in its initial state (max_delta_counter clamped to 1..15). */
void qempc_e2e_rx_init(qempc_e2e_rx_t *rx, uint8_t max_delta_counter, uint8_t sync_frames,
                       uint8_t max_no_new_or_repeated);

/* Forget the counter state: the next frame is INITIAL (outcomes are kept). */
void qempc_e2e_rx_reset(qempc_e2e_rx_t *rx);

/* The largest AliveCounter delta the next frame may have. */
uint8_t qempc_e2e_allowed_delta(const qempc_e2e_rx_t *rx);

/* A frame with a valid CRC and this AliveCounter arrived (sets lost). */
qempc_e2e_status_t qempc_e2e_receive(qempc_e2e_rx_t *rx, uint8_t alive_counter);

/* A frame arrived with a wrong CRC or length: WRONG_CRC, the window is not widened. */
qempc_e2e_status_t qempc_e2e_corrupted(qempc_e2e_rx_t *rx);

/* Once per receive cycle: NO_NEW_DATA if no frame came since the last call, else the
 * latest status; a cycle without a frame in sequence widens the window by one. */
qempc_e2e_status_t qempc_e2e_check(qempc_e2e_rx_t *rx);

/* True for the statuses whose frame is used: OK, OK_SOME_LOST, INITIAL. */
bool qempc_e2e_accepted(qempc_e2e_status_t status);

/* n + 1, saturating at UINT32_MAX: the cores' event counters (a Python int does not wrap). */
static inline uint32_t qempc_inc32(uint32_t n)
{
    uint32_t r = n;
    if (r < (uint32_t)UINT32_MAX) {
        r++;
    }
    return r;
}

#ifdef __cplusplus
}
#endif

#endif /* QEMPC_E2E_H */
