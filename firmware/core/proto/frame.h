/* frame.h - serial framing of protocol v2: COBS byte stuffing, 0x00 delimiter, CRC-32 with schema fingerprint.
 *
 * Frame on the wire:  COBS( id:u8 | payload | crc32:u32 LE ) 0x00
 * crc32 is CRC-32/ISO-HDLC (zlib's crc32: reflected polynomial 0xEDB88320, init and final xor 0xFFFFFFFF) over
 * id and payload, then over one more byte: the message's crc_extra (its schema fingerprint,
 * mflc_msg_info()->crc_extra), so a peer built from another schema fails the CRC instead of misreading fields
 * (protocol/PROTOCOL.md, with the residual error probability).
 * v1 framing (CRC-16/MCRF4XX instead of the CRC-32) is kept for the frozen messages only (HELLO, HELLO_ACK,
 * ERROR), so that a peer of protocol v1 can be told in words that the versions differ.
 * The deframer resynchronises at every 0x00: garbage before a frame is dropped, an oversize frame is dropped
 * whole, and a bad frame never prevents the next good one from decoding.
 */
#ifndef MFLC_FRAME_H
#define MFLC_FRAME_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "mflc_msgs.h"

/* Largest raw frame (id + payload + crc32) and its COBS-encoded size including the delimiter. */
#define MFLC_FRAME_MAX_RAW (1u + MFLC_MAX_PAYLOAD + 4u)
#define MFLC_FRAME_MAX_ENCODED (MFLC_FRAME_MAX_RAW + (MFLC_FRAME_MAX_RAW / 254u) + 1u + 1u)

/* Shortest encoded frame (COBS code byte, id, crc32; no payload). */
#define MFLC_FRAME_MIN_ENCODED 6u

/* Candidate frames tried behind leading garbage (resynchronisation), each one CRC-32 check. */
#define MFLC_RESYNC_TRIES 4

/* Accumulates CRC-16/MCRF4XX over len bytes; start with crc = 0xFFFF. Check value of "123456789": 0x6F91. */
uint16_t mflc_crc16_update(uint16_t crc, const uint8_t *data, size_t len);

/* CRC-32/ISO-HDLC continuation (zlib convention: start with 0, pass the previous result to continue).
 * Check value of "123456789": 0xCBF43926. */
uint32_t mflc_crc32_update(uint32_t crc, const uint8_t *data, size_t len);

/* Encodes msg as one v2 frame (with the trailing 0x00) into out[0..cap). Returns the byte count, or a negative
 * MFLC_ERROR_* (unknown id, NOSPACE, RANGE). */
MFLC_PROTO_WARN_UNUSED int mflc_frame_encode(const mflc_msg_t *msg, uint8_t *out, size_t cap);

/* Encodes a frozen message in v1 framing (CRC-16), for the answer to a peer of protocol v1. Returns the byte
 * count, -MFLC_ERROR_VERSION for a message that is not frozen, or another negative MFLC_ERROR_*. */
MFLC_PROTO_WARN_UNUSED int mflc_frame_encode_v1(const mflc_msg_t *msg, uint8_t *out, size_t cap);

/* Decodes one v2 frame given without its 0x00 delimiter, in place: buf is overwritten. Returns 0 and fills
 * *out, or -MFLC_ERROR_COBS, -MFLC_ERROR_LENGTH, -MFLC_ERROR_UNKNOWN_MSG, -MFLC_ERROR_CRC. */
MFLC_PROTO_WARN_UNUSED int mflc_frame_decode(uint8_t *buf, size_t len, mflc_msg_t *out);

/* As mflc_frame_decode, and also accepts a frozen message in v1 framing (*v1 = true then). */
MFLC_PROTO_WARN_UNUSED int mflc_frame_decode_any(uint8_t *buf, size_t len, mflc_msg_t *out, bool *v1);

/* Byte-at-a-time deframer with resynchronisation. Counters are for telemetry. */
typedef struct {
    uint8_t buf[MFLC_FRAME_MAX_ENCODED];
    uint8_t scratch[MFLC_FRAME_MAX_ENCODED]; /* decode is in place: buf is kept for resynchronisation */
    size_t len;
    bool overflow;       /* current frame exceeded the maximum: drop until the next delimiter */
    bool last_v1;        /* the message just decoded came in v1 framing (a frozen message of a v1 peer) */
    uint32_t frames_ok;  /* frames decoded */
    uint32_t errors;     /* frames dropped (any reason) */
    int last_error;      /* last negative MFLC_ERROR_* */
    uint32_t resyncs;    /* frames recovered from behind leading garbage */
} mflc_deframer_t;

/* Empties the deframer and clears its counters. */
void mflc_deframer_init(mflc_deframer_t *d);

/* Feeds one received byte. Returns 1 when *out holds a decoded message, 0 when more bytes are needed, or a
 * negative MFLC_ERROR_* when a frame was dropped (the deframer is already resynchronised). A whole delimited run
 * is also tried as a v1-framed frozen message (d->last_v1 tells); candidates behind garbage are v2 only. */
MFLC_PROTO_WARN_UNUSED int mflc_deframer_push(mflc_deframer_t *d, uint8_t byte, mflc_msg_t *out);

/* Feeds up to len received bytes, as mflc_deframer_push() byte by byte, but stops after the first delimiter:
 * returns how many bytes were consumed and sets *rc to push()'s result for that delimiter (or 0 when the
 * bytes ended without one). Call again with the rest. */
size_t mflc_deframer_feed(mflc_deframer_t *d, const uint8_t *bytes, size_t len, mflc_msg_t *out, int *rc);

#endif /* MFLC_FRAME_H */
