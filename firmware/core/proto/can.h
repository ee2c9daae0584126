/* can.h - the CAN mapping of the protocol (protocol/PROTOCOL.md, "CAN mapping"): identifiers, segmentation and
 * reassembly of the same messages as on serial, for classic CAN (8-byte frames). No heap, no floating point.
 *
 * Identifier (11 bits): priority:3 | msg_id:5 | node:3 (priority from protocol/schema.toml; node = the firmware
 * node the message concerns, both directions). Every frame's last byte is the tail byte
 * SOT:1 | EOT:1 | TOGGLE:1 | TRANSFER_ID:5.
 *   - single frame (SOT = EOT = 1, TOGGLE = 0): payload | tail, for payloads of at most 7 bytes;
 *   - transfer with header: length:u16 LE | crc16:u16 LE | payload, cut in 7-byte segments, every frame full
 *     but the last (zero-padded to 8 bytes), TOGGLE alternating from 0 (a one-frame transfer with header has
 *     TOGGLE = 1); crc16 = CRC-16/MCRF4XX over msg_id, payload, crc_extra (the v1 serial frame check).
 * The host's codec is host/mflc/protocol/can.py; both are checked against each other end to end
 * (tests/python/test_can_e2e.py) and protocol/mflc.dbc describes the frames for cantools.
 *
 * Bad input is dropped and counted, and never costs the next message: a frame for another node is ignored, an
 * unknown message id, a length the message cannot have, a continuation without its start, a toggle or transfer
 * id out of sequence (a frame lost), a transfer CRC mismatch or a reassembly that never completes (a new start
 * on its identifier, no free slot, or older than the expiry) each drop that transfer only.
 */
#ifndef MFLC_CAN_H
#define MFLC_CAN_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "mflc_msgs.h"

#define MFLC_CAN_MTU 8u                        /* classic CAN data bytes */
#define MFLC_CAN_SEG (MFLC_CAN_MTU - 1u)       /* data bytes per frame before the tail byte */
#define MFLC_CAN_HEADER 4u                     /* length:u16 | crc16:u16 of a transfer with header */
#define MFLC_CAN_BODY_MAX (MFLC_CAN_HEADER + MFLC_MAX_PAYLOAD)
/* Frames of the longest transfer (ceil(body / 7)). */
#define MFLC_CAN_MAX_FRAMES ((MFLC_CAN_BODY_MAX + MFLC_CAN_SEG - 1u) / MFLC_CAN_SEG)
/* Transfers reassembled at once (one per identifier; the host sends one message at a time, a second slot
 * lets a sensor frame overtake a table chunk on a shared bus). */
#define MFLC_CAN_RX_SLOTS 3u

#define MFLC_CAN_TAIL_SOT 0x80u
#define MFLC_CAN_TAIL_EOT 0x40u
#define MFLC_CAN_TAIL_TOGGLE 0x20u
#define MFLC_CAN_TAIL_TID 0x1Fu

/* One classic CAN frame. */
typedef struct {
    uint32_t id;   /* 11-bit identifier (29 bits when ext) */
    uint8_t len;   /* data length 0..8 (the DLC) */
    bool ext;      /* extended (29-bit) identifier: not part of the mapping */
    bool rtr;      /* remote frame: not part of the mapping */
    uint8_t data[MFLC_CAN_MTU];
} mflc_can_frame_t;

/* The identifier of message msg_id (priority from the schema) for node; 0 if an argument is out of range. */
uint16_t mflc_can_ident(uint8_t msg_id, uint8_t node);

/* A message being sent: its transfer body, and the next frame to produce. */
typedef struct {
    uint8_t body[MFLC_CAN_BODY_MAX];
    uint16_t body_len;
    uint16_t ident;
    uint16_t n_frames;
    uint16_t next;
    bool single;   /* payload | tail in one frame, no header */
    uint8_t tid;
} mflc_can_tx_t;

/* Starts sending msg to/from node with transfer id tid (0..31). Returns the number of frames, or a negative
 * MFLC_ERROR_* of the codec (unknown id, RANGE). */
MFLC_PROTO_WARN_UNUSED int mflc_can_tx_begin(mflc_can_tx_t *tx, const mflc_msg_t *msg, uint8_t node, uint8_t tid);

/* As mflc_can_tx_begin from an already encoded payload (a kept actuator frame sent again). */
MFLC_PROTO_WARN_UNUSED int mflc_can_tx_begin_payload(mflc_can_tx_t *tx, uint8_t msg_id, const uint8_t *payload,
                                                     size_t len, uint8_t node, uint8_t tid);

/* The next frame of the transfer into *f; false when all were produced. */
bool mflc_can_tx_next(mflc_can_tx_t *tx, mflc_can_frame_t *f);

/* A transfer being reassembled. */
typedef struct {
    bool active;
    uint16_t ident;
    uint8_t toggle;     /* TOGGLE the next frame must carry */
    uint8_t tid;
    uint16_t len;
    uint32_t started_ms;
    uint32_t age;       /* frames seen when it started (the oldest is evicted when no slot is free) */
    uint8_t buf[MFLC_CAN_MAX_FRAMES * MFLC_CAN_SEG]; /* the body and the last frame's padding */
} mflc_can_partial_t;

/* Receiver of one node: reassembly slots and the counters telemetry reports. */
typedef struct {
    uint8_t node;
    mflc_can_partial_t slot[MFLC_CAN_RX_SLOTS];
    uint32_t frames;        /* frames pushed (all) */
    uint32_t messages;      /* messages decoded */
    uint32_t other_node;    /* frames for another node, ignored (not errors) */
    uint32_t errors;        /* transfers or frames dropped, any reason (the sum of the ones below) */
    uint32_t unknown_id;    /* unknown message id, an extended identifier or a remote frame */
    uint32_t bad_length;    /* a length the message or the mapping cannot have (DLC 0, a short middle frame...) */
    uint32_t out_of_order;  /* continuation without start, toggle or transfer id out of sequence */
    uint32_t crc_errors;    /* transfer CRC mismatch */
    uint32_t abandoned;     /* reassemblies that never completed (replaced, evicted or expired) */
    int last_error;         /* last negative MFLC_ERROR_* */
} mflc_can_rx_t;

/* Empties the receiver for node (1..7) and clears its counters. */
void mflc_can_rx_init(mflc_can_rx_t *rx, uint8_t node);

/* Feeds one received frame at time now_ms. Returns 1 when *out holds a message, 0 when more frames are needed
 * (or the frame was for another node), or a negative MFLC_ERROR_* when the frame or its transfer was dropped:
 * UNKNOWN_MSG, LENGTH, STATE (out of sequence), CRC. */
MFLC_PROTO_WARN_UNUSED int mflc_can_rx_push(mflc_can_rx_t *rx, const mflc_can_frame_t *f, uint32_t now_ms,
                                            mflc_msg_t *out);

/* Drops the reassemblies started more than max_age_ms before now_ms; returns how many (counted abandoned). */
unsigned mflc_can_rx_expire(mflc_can_rx_t *rx, uint32_t now_ms, uint32_t max_age_ms);

#endif /* MFLC_CAN_H */
