/* can.c - CAN segmentation and reassembly of protocol messages (see can.h). */
#include "can.h"

#include <string.h>

#include "frame.h"

uint16_t mflc_can_ident(uint8_t msg_id, uint8_t node)
{
    const mflc_msg_info_t *info = mflc_msg_info(msg_id);
    if (info == NULL || msg_id == 0u || msg_id > 31u || node > 7u || info->priority > 7u) {
        return 0;
    }
    return (uint16_t)(((unsigned)info->priority << 8) | ((unsigned)msg_id << 3) | node);
}

static uint16_t transfer_crc(uint8_t msg_id, uint8_t crc_extra, const uint8_t *payload, size_t len)
{
    uint16_t crc = mflc_crc16_update(0xFFFFu, &msg_id, 1);
    crc = mflc_crc16_update(crc, payload, len);
    return mflc_crc16_update(crc, &crc_extra, 1);
}

int mflc_can_tx_begin_payload(mflc_can_tx_t *tx, uint8_t msg_id, const uint8_t *payload, size_t len, uint8_t node,
                              uint8_t tid)
{
    const mflc_msg_info_t *info = mflc_msg_info(msg_id);
    uint16_t ident = mflc_can_ident(msg_id, node);
    if (info == NULL || ident == 0u) {
        return -MFLC_ERROR_UNKNOWN_MSG;
    }
    if (len > MFLC_MAX_PAYLOAD) {
        return -MFLC_ERROR_RANGE;
    }
    tx->ident = ident;
    tx->tid = (uint8_t)(tid & MFLC_CAN_TAIL_TID);
    tx->next = 0;
    if (len <= MFLC_CAN_SEG) {
        tx->single = true;
        memcpy(tx->body, payload, len);
        tx->body_len = (uint16_t)len;
        tx->n_frames = 1;
        return 1;
    }
    tx->single = false;
    uint16_t crc = transfer_crc(msg_id, info->crc_extra, payload, len);
    tx->body[0] = (uint8_t)len;
    tx->body[1] = (uint8_t)(len >> 8);
    tx->body[2] = (uint8_t)crc;
    tx->body[3] = (uint8_t)(crc >> 8);
    memcpy(tx->body + MFLC_CAN_HEADER, payload, len);
    tx->body_len = (uint16_t)(len + MFLC_CAN_HEADER);
    tx->n_frames = (uint16_t)((tx->body_len + MFLC_CAN_SEG - 1u) / MFLC_CAN_SEG);
    return tx->n_frames;
}

int mflc_can_tx_begin(mflc_can_tx_t *tx, const mflc_msg_t *msg, uint8_t node, uint8_t tid)
{
    /* encode straight into the body after the header room, then move it if it is a single frame */
    int n = mflc_encode_payload(msg, tx->body + MFLC_CAN_HEADER, sizeof tx->body - MFLC_CAN_HEADER);
    if (n < 0) {
        return n;
    }
    const mflc_msg_info_t *info = mflc_msg_info(msg->id);
    uint16_t ident = mflc_can_ident(msg->id, node);
    if (info == NULL || ident == 0u) {
        return -MFLC_ERROR_UNKNOWN_MSG;
    }
    size_t len = (size_t)n;
    tx->ident = ident;
    tx->tid = (uint8_t)(tid & MFLC_CAN_TAIL_TID);
    tx->next = 0;
    if (len <= MFLC_CAN_SEG) {
        tx->single = true;
        memmove(tx->body, tx->body + MFLC_CAN_HEADER, len);
        tx->body_len = (uint16_t)len;
        tx->n_frames = 1;
        return 1;
    }
    tx->single = false;
    uint16_t crc = transfer_crc(msg->id, info->crc_extra, tx->body + MFLC_CAN_HEADER, len);
    tx->body[0] = (uint8_t)len;
    tx->body[1] = (uint8_t)(len >> 8);
    tx->body[2] = (uint8_t)crc;
    tx->body[3] = (uint8_t)(crc >> 8);
    tx->body_len = (uint16_t)(len + MFLC_CAN_HEADER);
    tx->n_frames = (uint16_t)((tx->body_len + MFLC_CAN_SEG - 1u) / MFLC_CAN_SEG);
    return tx->n_frames;
}

bool mflc_can_tx_next(mflc_can_tx_t *tx, mflc_can_frame_t *f)
{
    if (tx->next >= tx->n_frames) {
        return false;
    }
    f->id = tx->ident;
    f->ext = false;
    f->rtr = false;
    memset(f->data, 0, sizeof f->data);
    if (tx->single) {
        memcpy(f->data, tx->body, tx->body_len);
        f->data[tx->body_len] = (uint8_t)(MFLC_CAN_TAIL_SOT | MFLC_CAN_TAIL_EOT | tx->tid);
        f->len = (uint8_t)(tx->body_len + 1u);
        tx->next = 1;
        return true;
    }
    unsigned i = tx->next;
    size_t off = (size_t)i * MFLC_CAN_SEG;
    size_t n = tx->body_len - off < MFLC_CAN_SEG ? tx->body_len - off : MFLC_CAN_SEG;
    memcpy(f->data, tx->body + off, n);
    bool sot = i == 0u, eot = i + 1u == tx->n_frames;
    unsigned toggle = tx->n_frames == 1u ? 1u : (i & 1u);
    f->data[MFLC_CAN_SEG] = (uint8_t)((sot ? MFLC_CAN_TAIL_SOT : 0u) | (eot ? MFLC_CAN_TAIL_EOT : 0u) |
                                      (toggle ? MFLC_CAN_TAIL_TOGGLE : 0u) | tx->tid);
    f->len = MFLC_CAN_MTU; /* every frame of a transfer with header is full, the last zero-padded */
    tx->next++;
    return true;
}

void mflc_can_rx_init(mflc_can_rx_t *rx, uint8_t node)
{
    memset(rx, 0, sizeof *rx);
    rx->node = node;
}

static int fail(mflc_can_rx_t *rx, uint32_t *counter, int err)
{
    (*counter)++;
    rx->errors++;
    rx->last_error = -err;
    return -err;
}

static mflc_can_partial_t *find_slot(mflc_can_rx_t *rx, uint16_t ident)
{
    for (unsigned i = 0; i < MFLC_CAN_RX_SLOTS; i++) {
        if (rx->slot[i].active && rx->slot[i].ident == ident) {
            return &rx->slot[i];
        }
    }
    return NULL;
}

/* A transfer with header complete in body[0..len): check its header and CRC, decode. */
static int finish(mflc_can_rx_t *rx, uint8_t msg_id, const uint8_t *body, size_t len, mflc_msg_t *out)
{
    if (len < MFLC_CAN_HEADER) {
        return fail(rx, &rx->bad_length, MFLC_ERROR_LENGTH);
    }
    size_t plen = (size_t)body[0] | ((size_t)body[1] << 8);
    uint16_t crc = (uint16_t)(body[2] | (body[3] << 8));
    /* the payload fills the frames but the last, whose padding is shorter than one segment */
    if (plen + MFLC_CAN_HEADER > len || len - (plen + MFLC_CAN_HEADER) >= MFLC_CAN_SEG) {
        return fail(rx, &rx->bad_length, MFLC_ERROR_LENGTH);
    }
    const mflc_msg_info_t *info = mflc_msg_info(msg_id);
    if (transfer_crc(msg_id, info->crc_extra, body + MFLC_CAN_HEADER, plen) != crc) {
        return fail(rx, &rx->crc_errors, MFLC_ERROR_CRC);
    }
    if (mflc_decode_payload(msg_id, body + MFLC_CAN_HEADER, plen, out) != 0) {
        return fail(rx, &rx->bad_length, MFLC_ERROR_LENGTH);
    }
    rx->messages++;
    return 1;
}

int mflc_can_rx_push(mflc_can_rx_t *rx, const mflc_can_frame_t *f, uint32_t now_ms, mflc_msg_t *out)
{
    rx->frames++;
    if (f->ext || f->rtr) {
        return fail(rx, &rx->unknown_id, MFLC_ERROR_UNKNOWN_MSG);
    }
    uint16_t ident = (uint16_t)(f->id & 0x7FFu);
    if ((ident & 7u) != rx->node) {
        rx->other_node++;
        return 0;
    }
    uint8_t msg_id = (uint8_t)((ident >> 3) & 0x1Fu);
    if (mflc_msg_info(msg_id) == NULL || mflc_can_ident(msg_id, rx->node) != ident) {
        return fail(rx, &rx->unknown_id, MFLC_ERROR_UNKNOWN_MSG); /* no such message, or not at this priority */
    }
    if (f->len == 0u || f->len > MFLC_CAN_MTU) {
        return fail(rx, &rx->bad_length, MFLC_ERROR_LENGTH);
    }
    uint8_t tail = f->data[f->len - 1u];
    bool sot = (tail & MFLC_CAN_TAIL_SOT) != 0u, eot = (tail & MFLC_CAN_TAIL_EOT) != 0u;
    uint8_t toggle = (tail & MFLC_CAN_TAIL_TOGGLE) ? 1u : 0u, tid = (uint8_t)(tail & MFLC_CAN_TAIL_TID);
    size_t seg = f->len - 1u;
    mflc_can_partial_t *p = find_slot(rx, ident);
    if (sot && p != NULL) {
        p->active = false; /* a new start on this identifier: the one in progress never completes */
        rx->abandoned++;
        rx->errors++;
        p = NULL;
    }
    if (sot && eot) {
        if (toggle == 0u) {
            if (mflc_decode_payload(msg_id, f->data, seg, out) != 0) {
                return fail(rx, &rx->bad_length, MFLC_ERROR_LENGTH);
            }
            rx->messages++;
            return 1;
        }
        return finish(rx, msg_id, f->data, seg, out);
    }
    if (sot) {
        if (f->len != MFLC_CAN_MTU) {
            return fail(rx, &rx->bad_length, MFLC_ERROR_LENGTH); /* only the last frame may be short */
        }
        mflc_can_partial_t *slot = NULL;
        for (unsigned i = 0; i < MFLC_CAN_RX_SLOTS && slot == NULL; i++) {
            if (!rx->slot[i].active) {
                slot = &rx->slot[i];
            }
        }
        if (slot == NULL) { /* all busy: the oldest never completed */
            slot = &rx->slot[0];
            for (unsigned i = 1; i < MFLC_CAN_RX_SLOTS; i++) {
                if (rx->slot[i].age < slot->age) {
                    slot = &rx->slot[i];
                }
            }
            rx->abandoned++;
            rx->errors++;
        }
        slot->active = true;
        slot->ident = ident;
        slot->toggle = 1;
        slot->tid = tid;
        slot->started_ms = now_ms;
        slot->age = rx->frames;
        memcpy(slot->buf, f->data, seg);
        slot->len = (uint16_t)seg;
        return 0;
    }
    if (p == NULL) {
        return fail(rx, &rx->out_of_order, MFLC_ERROR_STATE); /* continuation without its start frame */
    }
    if (toggle != p->toggle || tid != p->tid) {
        p->active = false; /* a frame was lost (or repeated): this transfer cannot complete */
        return fail(rx, &rx->out_of_order, MFLC_ERROR_STATE);
    }
    if ((!eot && f->len != MFLC_CAN_MTU) || p->len + seg > sizeof p->buf) {
        p->active = false;
        return fail(rx, &rx->bad_length, MFLC_ERROR_LENGTH);
    }
    memcpy(p->buf + p->len, f->data, seg);
    p->len = (uint16_t)(p->len + seg);
    p->toggle ^= 1u;
    if (!eot) {
        return 0;
    }
    p->active = false;
    return finish(rx, msg_id, p->buf, p->len, out);
}

unsigned mflc_can_rx_expire(mflc_can_rx_t *rx, uint32_t now_ms, uint32_t max_age_ms)
{
    unsigned n = 0;
    for (unsigned i = 0; i < MFLC_CAN_RX_SLOTS; i++) {
        mflc_can_partial_t *p = &rx->slot[i];
        if (p->active && (uint32_t)(now_ms - p->started_ms) > max_age_ms) {
            p->active = false;
            rx->abandoned++;
            rx->errors++;
            n++;
        }
    }
    return n;
}
