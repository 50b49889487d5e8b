/*
 * qempc_e2e.c - CRC-8 SAE J1850 and the E2E profile 1 receiver of the qempc contract.
 * Mirrors dbc/codec.py (crc8_j1850, _Layout.crc, E2EReceiver) rule for rule.
 */
#include "qempc_e2e.h"

static uint8_t crc8_update(uint8_t crc, uint8_t byte)
{
    uint8_t c = (uint8_t)(crc ^ byte);
    unsigned int bit;

    for (bit = 0u; bit < 8u; bit++) {
        if ((c & 0x80u) != 0u) {
            c = (uint8_t)((uint8_t)(c << 1u) ^ (uint8_t)QEMPC_CRC8_POLY);
        } else {
            c = (uint8_t)(c << 1u);
        }
    }
    return c;
}

uint8_t qempc_crc8_j1850(const uint8_t *data, size_t len)
{
    uint8_t crc = 0xFFu;
    size_t i;

    for (i = 0u; i < len; i++) {
        crc = crc8_update(crc, data[i]);
    }
    return (uint8_t)(crc ^ 0xFFu);
}

uint8_t qempc_e2e_crc(const uint8_t *data, size_t len, size_t crc_byte, uint16_t data_id)
{
    uint8_t crc = 0xFFu;
    size_t i;

    for (i = 0u; i < len; i++) {
        if (i != crc_byte) {
            crc = crc8_update(crc, data[i]);
        }
    }
    crc = crc8_update(crc, (uint8_t)(data_id & 0xFFu));
    crc = crc8_update(crc, (uint8_t)(data_id >> 8u));
    return (uint8_t)(crc ^ 0xFFu);
}

static qempc_e2e_status_t set_status(qempc_e2e_rx_t *rx, qempc_e2e_status_t status)
{
    rx->status = (uint8_t)status;
    rx->outcomes[(unsigned int)status]++;
    if ((status == QEMPC_E2E_REPEATED) || (status == QEMPC_E2E_NO_NEW_DATA)) {
        if (rx->stale < 255u) {
            rx->stale++;
        }
    }
    return status;
}

void qempc_e2e_rx_reset(qempc_e2e_rx_t *rx)
{
    rx->last_counter = QEMPC_E2E_NO_COUNTER;
    rx->sync_remaining = 0u;
    rx->missed = 0u;
    rx->lost = 0u;
    rx->status = (uint8_t)QEMPC_E2E_NO_NEW_DATA;
    rx->fresh = 0u;
    rx->stale = 0u;
    rx->advanced = 0u;
}

void qempc_e2e_rx_init(qempc_e2e_rx_t *rx, uint8_t max_delta_counter, uint8_t sync_frames,
                       uint8_t max_no_new_or_repeated)
{
    unsigned int i;
    uint8_t delta = max_delta_counter;

    for (i = 0u; i < QEMPC_E2E_N_STATUS; i++) {
        rx->outcomes[i] = 0u;
    }
    if (delta < 1u) {
        delta = 1u;
    }
    if (delta > (QEMPC_E2E_COUNTER_MODULO - 1u)) {
        delta = (uint8_t)(QEMPC_E2E_COUNTER_MODULO - 1u);
    }
    rx->max_delta_counter = delta;
    rx->sync_frames = sync_frames;
    rx->max_no_new_or_repeated = max_no_new_or_repeated;
    rx->reserved = 0u;
    qempc_e2e_rx_reset(rx);
}

uint8_t qempc_e2e_allowed_delta(const qempc_e2e_rx_t *rx)
{
    unsigned int allowed = (unsigned int)rx->max_delta_counter + (unsigned int)rx->missed;

    if (allowed > (QEMPC_E2E_COUNTER_MODULO - 1u)) {
        allowed = QEMPC_E2E_COUNTER_MODULO - 1u;
    }
    return (uint8_t)allowed;
}

qempc_e2e_status_t qempc_e2e_receive(qempc_e2e_rx_t *rx, uint8_t alive_counter)
{
    const uint8_t counter = (uint8_t)(alive_counter & 0x0Fu);
    uint8_t delta;
    uint8_t stale;
    bool in_sequence;

    rx->fresh = 1u;
    rx->lost = 0u;
    if (rx->last_counter == QEMPC_E2E_NO_COUNTER) {
        rx->last_counter = counter;
        rx->missed = 0u;
        rx->sync_remaining = 0u;
        rx->stale = 0u;
        rx->advanced = 1u;
        return set_status(rx, QEMPC_E2E_INITIAL);
    }
    delta = (uint8_t)((uint8_t)(counter - rx->last_counter) & 0x0Fu);
    if (delta == 0u) {
        return set_status(rx, QEMPC_E2E_REPEATED);
    }
    in_sequence = (delta <= qempc_e2e_allowed_delta(rx));
    stale = rx->stale;
    rx->stale = 0u;
    rx->last_counter = counter;
    rx->missed = 0u;
    rx->advanced = 1u;
    if (!in_sequence) {
        rx->sync_remaining = rx->sync_frames;
        return set_status(rx, QEMPC_E2E_WRONG_SEQUENCE);
    }
    if ((rx->max_no_new_or_repeated != QEMPC_E2E_MAX_NO_NEW_OFF) &&
        (stale > rx->max_no_new_or_repeated)) {
        rx->sync_remaining = rx->sync_frames;
    }
    if (rx->sync_remaining != 0u) {
        rx->sync_remaining--;
        return set_status(rx, QEMPC_E2E_SYNC);
    }
    rx->lost = (uint8_t)(delta - 1u);
    return set_status(rx, (delta == 1u) ? QEMPC_E2E_OK : QEMPC_E2E_OK_SOME_LOST);
}

qempc_e2e_status_t qempc_e2e_corrupted(qempc_e2e_rx_t *rx)
{
    rx->fresh = 1u;
    return set_status(rx, QEMPC_E2E_WRONG_CRC);
}

qempc_e2e_status_t qempc_e2e_check(qempc_e2e_rx_t *rx)
{
    if (rx->advanced == 0u) {
        if (rx->missed < (QEMPC_E2E_COUNTER_MODULO - 1u)) {
            rx->missed++;
        }
    }
    rx->advanced = 0u;
    if (rx->fresh != 0u) {
        rx->fresh = 0u;
        return (qempc_e2e_status_t)rx->status;
    }
    return set_status(rx, QEMPC_E2E_NO_NEW_DATA);
}

bool qempc_e2e_accepted(qempc_e2e_status_t status)
{
    return (status == QEMPC_E2E_OK) || (status == QEMPC_E2E_OK_SOME_LOST) ||
           (status == QEMPC_E2E_INITIAL);
}
