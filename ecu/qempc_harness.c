/*
 * qempc_harness.c - batch driver of the receiver for the differential tests.
 */
#include <string.h>

#include "qempc_harness.h"

#if QEMPC_MAX_SIGNALS > QEMPC_HARNESS_VALUES
#error "a message has more signals than the harness record holds"
#endif

size_t qempc_harness_size(void)
{
    return sizeof(qempc_harness_t);
}

void qempc_harness_init(qempc_harness_t *h, uint8_t sync_frames, uint8_t max_no_new_or_repeated)
{
    qempc_decoder_init(&h->dec, sync_frames, max_no_new_or_repeated);
    qempc_encoder_init(&h->enc);
}

static void put_state(const qempc_harness_t *h, uint8_t message, uint8_t *rec)
{
    const qempc_e2e_rx_t *rx;

    rec[1] = message;
    if (message >= QEMPC_N_MESSAGES) {
        return;
    }
    rx = &h->dec.rx[message];
    rec[2] = rx->status;
    rec[4] = rx->lost;
    rec[5] = qempc_e2e_allowed_delta(rx);
    rec[6] = rx->sync_remaining;
    rec[7] = rx->last_counter;
}

static void run_one(qempc_harness_t *h, const uint8_t *in, uint8_t *rec)
{
    qempc_can_frame_t frame;
    qempc_decoded_t out;
    qempc_rx_result_t result;
    qempc_e2e_status_t status;
    uint8_t message = in[4];
    unsigned int i;

    (void)memset(rec, 0, QEMPC_HARNESS_OUT_SIZE);
    rec[3] = 0xFFu;
    switch (in[0]) {
    case 0u:
        (void)memset(&frame, 0, sizeof(frame));
        frame.flags = in[1];
        frame.dlc = in[2];
        frame.len = (in[3] > QEMPC_CAN_MAX_DLEN) ? (uint8_t)QEMPC_CAN_MAX_DLEN : in[3];
        frame.id = (uint32_t)in[8] | ((uint32_t)in[9] << 8u) | ((uint32_t)in[10] << 16u) |
                   ((uint32_t)in[11] << 24u);
        (void)memcpy(frame.data, &in[12], frame.len);
        result = qempc_decode(&h->dec, &frame, &out);
        rec[0] = (uint8_t)result;
        message = out.message;
        if (result == QEMPC_RX_ACCEPTED) {
            rec[3] = out.signals.counter;
            for (i = 0u; i < 4u; i++) {
                rec[8u + i] = (uint8_t)(out.signals.present >> (8u * i));
            }
            for (i = 0u; i < QEMPC_MAX_SIGNALS; i++) {
                (void)memcpy(&rec[16u + 8u * i], &out.signals.value[i], sizeof(double));
            }
        }
        break;
    case 1u:
        status = qempc_check(&h->dec, message);
        rec[0] = (uint8_t)status;
        break;
    case 2u:
        qempc_decoder_reset(&h->dec, message);
        break;
    case 3u:
        if ((message < QEMPC_N_MESSAGES) && (in[3] <= 8u)) {
            (void)memcpy(&rec[16], &in[12], in[3]);
            rec[0] = qempc_protect(&h->enc, message, &rec[16], in[3]);
        } else {
            rec[0] = 0xFFu;
        }
        break;
    default:
        rec[0] = 0xFFu;
        break;
    }
    put_state(h, message, rec);
}

size_t qempc_harness_run(qempc_harness_t *h, const uint8_t *in, size_t n, uint8_t *out)
{
    size_t k;

    for (k = 0u; k < n; k++) {
        run_one(h, &in[k * QEMPC_HARNESS_IN_SIZE], &out[k * QEMPC_HARNESS_OUT_SIZE]);
    }
    return n;
}

size_t qempc_harness_counters(const qempc_harness_t *h, uint32_t *out)
{
    size_t k = 0u;
    unsigned int i;
    unsigned int j;

    out[k++] = h->dec.accepted;
    for (i = 0u; i < QEMPC_RX_N_RESULTS; i++) {
        out[k++] = h->dec.rejections[i];
    }
    for (i = 0u; i < QEMPC_N_MESSAGES; i++) {
        out[k++] = h->dec.lost[i];
    }
    for (i = 0u; i < QEMPC_N_MESSAGES; i++) {
        for (j = 0u; j < QEMPC_E2E_N_STATUS; j++) {
            out[k++] = h->dec.rx[i].outcomes[j];
        }
    }
    return k;
}
