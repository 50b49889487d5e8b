/*
 * qempc_rx.c - frame checks, decoding and E2E of the qempc contract (dbc.codec.FrameDecoder).
 */
#include "qempc_rx.h"

void qempc_decoder_init(qempc_decoder_t *dec, uint8_t sync_frames, uint8_t max_no_new_or_repeated)
{
    unsigned int i;

    for (i = 0u; i < QEMPC_N_MESSAGES; i++) {
        qempc_e2e_rx_init(&dec->rx[i], qempc_contract[i].max_delta_counter, sync_frames,
                          max_no_new_or_repeated);
        dec->lost[i] = 0u;
    }
    for (i = 0u; i < QEMPC_RX_N_RESULTS; i++) {
        dec->rejections[i] = 0u;
    }
    dec->accepted = 0u;
}

uint8_t qempc_message_index(uint32_t frame_id)
{
    unsigned int i;

    for (i = 0u; i < QEMPC_N_MESSAGES; i++) {
        if (qempc_contract[i].frame_id == frame_id) {
            return (uint8_t)i;
        }
    }
    return QEMPC_NO_MESSAGE;
}

static qempc_rx_result_t check_frame(qempc_decoder_t *dec, const qempc_can_frame_t *frame,
                                     qempc_decoded_t *out)
{
    const qempc_msg_desc_t *msg;
    qempc_e2e_rx_t *rx;
    qempc_e2e_status_t status;
    uint8_t index;

    if ((frame->flags & QEMPC_FRAME_ERROR) != 0u) {
        return QEMPC_RX_ERROR_FRAME;
    }
    if ((frame->flags & QEMPC_FRAME_REMOTE) != 0u) {
        return QEMPC_RX_REMOTE_FRAME;
    }
    if ((frame->flags & QEMPC_FRAME_FD) != 0u) {
        return QEMPC_RX_CAN_FD_FRAME;
    }
    if ((frame->flags & QEMPC_FRAME_EXTENDED) != 0u) {
        return QEMPC_RX_UNKNOWN_ID;
    }
    index = qempc_message_index(frame->id);
    if (index == QEMPC_NO_MESSAGE) {
        return QEMPC_RX_UNKNOWN_ID;
    }
    out->message = index;
    msg = &qempc_contract[index];
    rx = &dec->rx[index];
    if ((frame->dlc != msg->length) || (frame->len != msg->length)) {
        (void)qempc_e2e_corrupted(rx);
        return QEMPC_RX_BAD_LENGTH;
    }
    if (frame->data[msg->crc_byte] != qempc_e2e_crc(frame->data, msg->length, msg->crc_byte,
                                                    msg->data_id)) {
        (void)qempc_e2e_corrupted(rx);
        return QEMPC_RX_BAD_CRC;
    }
    msg->unpack(frame->data, &out->signals);
    status = qempc_e2e_receive(rx, out->signals.counter);
    if (status == QEMPC_E2E_REPEATED) {
        return QEMPC_RX_REPEATED;
    }
    if (status == QEMPC_E2E_WRONG_SEQUENCE) {
        return QEMPC_RX_WRONG_SEQUENCE;
    }
    if (!qempc_e2e_accepted(status)) {
        return QEMPC_RX_SYNC;
    }
    out->lost = rx->lost;
    if (out->signals.in_range == 0u) {
        return QEMPC_RX_OUT_OF_RANGE;
    }
    return QEMPC_RX_ACCEPTED;
}

qempc_rx_result_t qempc_decode(qempc_decoder_t *dec, const qempc_can_frame_t *frame,
                               qempc_decoded_t *out)
{
    qempc_rx_result_t result;
    unsigned int i;

    out->message = QEMPC_NO_MESSAGE;
    out->lost = 0u;
    out->signals.present = 0u;
    out->signals.counter = 0u;
    out->signals.in_range = 0u;
    for (i = 0u; i < QEMPC_MAX_SIGNALS; i++) {
        out->signals.value[i] = 0.0;
    }
    result = check_frame(dec, frame, out);
    if (result == QEMPC_RX_ACCEPTED) {
        dec->accepted++;
        dec->lost[out->message] += out->lost;
    } else {
        dec->rejections[(unsigned int)result]++;
    }
    return result;
}

qempc_e2e_status_t qempc_check(qempc_decoder_t *dec, uint8_t message)
{
    if (message >= QEMPC_N_MESSAGES) {
        return QEMPC_E2E_NO_NEW_DATA;
    }
    return qempc_e2e_check(&dec->rx[message]);
}

void qempc_decoder_reset(qempc_decoder_t *dec, uint8_t message)
{
    unsigned int i;

    for (i = 0u; i < QEMPC_N_MESSAGES; i++) {
        if ((message == QEMPC_NO_MESSAGE) || (message == i)) {
            qempc_e2e_rx_reset(&dec->rx[i]);
        }
    }
}

void qempc_encoder_init(qempc_encoder_t *enc)
{
    unsigned int i;

    for (i = 0u; i < QEMPC_N_MESSAGES; i++) {
        enc->counter[i] = QEMPC_E2E_NO_COUNTER;
    }
}

uint8_t qempc_protect(qempc_encoder_t *enc, uint8_t message, uint8_t *data, size_t length)
{
    const qempc_msg_desc_t *msg;
    uint8_t counter;
    uint8_t mask;

    if ((message >= QEMPC_N_MESSAGES) || (length != qempc_contract[message].length)) {
        return 0xFFu;
    }
    msg = &qempc_contract[message];
    counter = (enc->counter[message] == QEMPC_E2E_NO_COUNTER)
                  ? 0u
                  : (uint8_t)((enc->counter[message] + 1u) & 0x0Fu);
    mask = (uint8_t)(0x0Fu << msg->counter_shift);
    data[msg->counter_byte] = (uint8_t)((data[msg->counter_byte] & (uint8_t)~mask) |
                                        (uint8_t)(counter << msg->counter_shift));
    data[msg->crc_byte] = qempc_e2e_crc(data, msg->length, msg->crc_byte, msg->data_id);
    enc->counter[message] = counter;
    return counter;
}
