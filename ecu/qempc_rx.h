/*
 * qempc_rx.h - receive (and transmit) side of the qempc CAN contract, C99.
 *
 * qempc_decode() decides on a received frame exactly as dbc.codec.FrameDecoder.decode:
 * frame type, id, length, CRC, E2E profile 1 counter check, signal ranges, in this
 * order; signals are unpacked and scaled by the code `cantools generate_c_source`
 * generates from dbc/clutch.dbc, called through the message table qempc_contract[]
 * that ecu/qempc_gen.py generates from the same DBC (qempc_contract.h/.c).
 *
 * No dynamic memory, no I/O: all state lives in the caller-owned qempc_decoder_t /
 * qempc_encoder_t.
 */
#ifndef QEMPC_RX_H
#define QEMPC_RX_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "qempc_contract.h" /* generated: QEMPC_N_MESSAGES, QEMPC_MAX_SIGNALS, QEMPC_MSG_* */
#include "qempc_e2e.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Largest payload a frame can carry (CAN FD). */
#define QEMPC_CAN_MAX_DLEN 64u
/* qempc_can_frame_t.flags */
#define QEMPC_FRAME_EXTENDED 0x01u
#define QEMPC_FRAME_REMOTE 0x02u
#define QEMPC_FRAME_ERROR 0x04u
#define QEMPC_FRAME_FD 0x08u
/* Message index of a frame whose id is not in the contract. */
#define QEMPC_NO_MESSAGE 0xFFu

/* Outcome of qempc_decode; rejections are the FrameError reasons of dbc/errors.py. */
typedef enum {
    QEMPC_RX_ACCEPTED = 0,
    QEMPC_RX_UNKNOWN_ID = 1,      /* unknown_id */
    QEMPC_RX_ERROR_FRAME = 2,     /* error_frame */
    QEMPC_RX_REMOTE_FRAME = 3,    /* remote_frame */
    QEMPC_RX_CAN_FD_FRAME = 4,    /* can_fd_frame */
    QEMPC_RX_BAD_LENGTH = 5,      /* bad_length */
    QEMPC_RX_BAD_CRC = 6,         /* bad_crc */
    QEMPC_RX_REPEATED = 7,        /* counter (E2E REPEATED) */
    QEMPC_RX_WRONG_SEQUENCE = 8,  /* wrong_sequence */
    QEMPC_RX_SYNC = 9,            /* sync */
    QEMPC_RX_OUT_OF_RANGE = 10    /* out_of_range */
} qempc_rx_result_t;

#define QEMPC_RX_N_RESULTS 11u

typedef struct {
    uint32_t id;                        /* arbitration id */
    uint8_t flags;                      /* QEMPC_FRAME_* */
    uint8_t dlc;                        /* data length code as received */
    uint8_t len;                        /* payload bytes in data */
    uint8_t reserved;
    uint8_t data[QEMPC_CAN_MAX_DLEN];
} qempc_can_frame_t;

/* The unpacked, scaled signals of one frame (filled by the generated unpack functions). */
typedef struct {
    double value[QEMPC_MAX_SIGNALS];    /* physical (SI) values, DBC signal order, no Crc/AliveCounter */
    uint32_t present;                   /* bit i: value[i] is in this frame (multiplexed pages) */
    uint8_t counter;                    /* AliveCounter */
    uint8_t in_range;                   /* every present raw value in its DBC range or a choice */
    uint8_t reserved[2];
} qempc_signals_t;

typedef void (*qempc_unpack_fn)(const uint8_t *data, qempc_signals_t *out);

/* One message of the contract (generated from the DBC). */
typedef struct {
    const char *name;
    const char *const *signal_names;    /* n_signals names, value order */
    qempc_unpack_fn unpack;
    uint32_t frame_id;
    uint16_t data_id;                   /* E2EDataId */
    uint8_t length;
    uint8_t crc_byte;
    uint8_t counter_byte;               /* AliveCounter: bits [shift, shift + 4) of this byte */
    uint8_t counter_shift;
    uint8_t max_delta_counter;          /* E2EMaxDeltaCounter */
    uint8_t n_signals;
    uint8_t reserved[4];                /* no implicit padding on 32- and 64-bit targets */
} qempc_msg_desc_t;

extern const qempc_msg_desc_t qempc_contract[QEMPC_N_MESSAGES];

typedef struct {
    qempc_e2e_rx_t rx[QEMPC_N_MESSAGES];
    uint32_t rejections[QEMPC_RX_N_RESULTS]; /* [QEMPC_RX_ACCEPTED] unused */
    uint32_t lost[QEMPC_N_MESSAGES];
    uint32_t accepted;
} qempc_decoder_t;

/* A decoded frame (valid when qempc_decode returns QEMPC_RX_ACCEPTED). */
typedef struct {
    qempc_signals_t signals;
    uint8_t message;                    /* index into qempc_contract, QEMPC_NO_MESSAGE */
    uint8_t lost;                       /* frames lost before this one */
    uint8_t reserved[6];
} qempc_decoded_t;

/* All receivers in their initial state, E2EMaxDeltaCounter of the DBC per message;
 * sync_frames and max_no_new_or_repeated (QEMPC_E2E_MAX_NO_NEW_OFF: off) for all. */
void qempc_decoder_init(qempc_decoder_t *dec, uint8_t sync_frames, uint8_t max_no_new_or_repeated);

/* Index of a standard id in qempc_contract, or QEMPC_NO_MESSAGE. */
uint8_t qempc_message_index(uint32_t frame_id);

/* Validate and decode one frame; out->message is set whenever the id is known. */
qempc_rx_result_t qempc_decode(qempc_decoder_t *dec, const qempc_can_frame_t *frame,
                               qempc_decoded_t *out);

/* Once per receive cycle of a message (FrameDecoder.check); QEMPC_E2E_NO_NEW_DATA for a bad index. */
qempc_e2e_status_t qempc_check(qempc_decoder_t *dec, uint8_t message);

/* Forget the counter state of one message, or of all with QEMPC_NO_MESSAGE. */
void qempc_decoder_reset(qempc_decoder_t *dec, uint8_t message);

/* Transmit side: AliveCounter per message, incremented per sent frame (FrameEncoder). */
typedef struct {
    uint8_t counter[QEMPC_N_MESSAGES];  /* last sent, QEMPC_E2E_NO_COUNTER: none yet */
} qempc_encoder_t;

void qempc_encoder_init(qempc_encoder_t *enc);

/* Fill AliveCounter (the next one) and Crc of a packed payload of length bytes of
 * message (data as cantools' pack wrote it); returns the counter, or 0xFF for a bad
 * index or length. */
uint8_t qempc_protect(qempc_encoder_t *enc, uint8_t message, uint8_t *data, size_t length);

#ifdef __cplusplus
}
#endif

#endif /* QEMPC_RX_H */
