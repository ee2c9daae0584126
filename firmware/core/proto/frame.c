/* frame.c - COBS framing with CRC-32 and the per-message schema fingerprint, and the v1 framing of the frozen
 * messages (see frame.h). */
#include "frame.h"

#include <string.h>

/* CRC-16/MCRF4XX (v1 framing of the frozen messages only, so never on the tick path): the X.25 byte update
 * tmp = b ^ lo(crc); tmp ^= tmp << 4; crc = crc >> 8 ^ tmp << 8 ^ tmp << 3 ^ tmp >> 4, without a table (512 B of
 * flash saved for a few handshake frames). */
uint16_t mflc_crc16_update(uint16_t crc, const uint8_t *data, size_t len)
{
    for (size_t i = 0; i < len; i++) {
        uint8_t t = (uint8_t)(data[i] ^ (uint8_t)crc);
        t = (uint8_t)(t ^ (uint8_t)(t << 4));
        crc = (uint16_t)((crc >> 8) ^ ((uint16_t)t << 8) ^ ((uint16_t)t << 3) ^ (t >> 4));
    }
    return crc;
}

/* CRC-32/ISO-HDLC (reflected polynomial 0xEDB88320) by table: T[i] = eight reflected shift steps of byte i,
 * c = (c >> 8) ^ T[(c ^ b) & 0xFF] per byte: one load, two xors and a shift (the table is the one zlib uses).
 * The table is built in RAM on first use (1 KB of SRAM instead of 1 KB of the 32 KiB flash budget, issue 15);
 * a second builder, if any, writes the same values. */
static uint32_t k_crc32[256];
static volatile uint8_t k_crc32_ready;

static void crc32_table_build(void)
{
    for (uint32_t i = 0; i < 256u; i++) {
        uint32_t c = i;
        for (unsigned k = 0; k < 8u; k++) {
            c = (c & 1u) ? (c >> 1) ^ 0xEDB88320u : c >> 1;
        }
        k_crc32[i] = c;
    }
    k_crc32_ready = 1u;
}

static inline __attribute__((always_inline)) uint32_t crc32_byte(uint32_t c, uint8_t b)
{
    return (c >> 8) ^ k_crc32[(uint8_t)(c ^ b)];
}

uint32_t mflc_crc32_update(uint32_t crc, const uint8_t *data, size_t len)
{
    if (!k_crc32_ready) crc32_table_build();
    uint32_t c = crc ^ 0xFFFFFFFFu;
    for (size_t i = 0; i < len; i++) {
        c = crc32_byte(c, data[i]);
    }
    return c ^ 0xFFFFFFFFu;
}

/* COBS encoder state: out[code_at] receives the code of the block being written, o is the next free byte. */
typedef struct {
    uint8_t *out;
    size_t o, code_at;
    uint8_t code;
} cobs_enc_t;

/* One byte through COBS: each block is a code byte (distance to the next zero, 0xFF = 254 data bytes and no
 * zero) followed by its data. */
static inline __attribute__((always_inline)) void cobs_put(cobs_enc_t *e, uint8_t b)
{
    if (b == 0) {
        e->out[e->code_at] = e->code;
        e->code_at = e->o++;
        e->code = 1;
    } else {
        e->out[e->o++] = b;
        if (++e->code == 0xFFu) {
            e->out[e->code_at] = e->code;
            e->code_at = e->o++;
            e->code = 1;
        }
    }
}

/* Payload of msg into raw[1..], id into raw[0]; returns id + payload length or a negative error. */
static int frame_raw(const mflc_msg_t *msg, uint8_t *raw, const mflc_msg_info_t **info)
{
    *info = mflc_msg_info(msg->id);
    if (*info == NULL) {
        return -MFLC_ERROR_UNKNOWN_MSG;
    }
    raw[0] = msg->id;
    int n = mflc_encode_payload(msg, &raw[1], MFLC_MAX_PAYLOAD);
    return n < 0 ? n : n + 1;
}

/* One frame of msg into out: v2 (CRC-32, one pass with COBS) or, for a frozen message, v1 (CRC-16). One
 * function for both (not inlined into each caller: the v1 path is a few handshake frames, flash is tight). */
__attribute__((noinline)) static int frame_encode(const mflc_msg_t *msg, uint8_t *out, size_t cap, bool v1)
{
    uint8_t raw[MFLC_FRAME_MAX_RAW];
    const mflc_msg_info_t *info;
    int n = frame_raw(msg, raw, &info);
    if (n < 0) {
        return n;
    }
    if (v1 && !info->frozen) {
        return -MFLC_ERROR_VERSION;
    }
    size_t blen = (size_t)n;          /* id + payload */
    size_t tail = v1 ? 2u : 4u;       /* crc16 or crc32 */
    size_t rlen = blen + tail;
    size_t worst = rlen + rlen / 254u + 2u;
    if (cap < worst) {
        return -MFLC_ERROR_NOSPACE;
    }
    cobs_enc_t e = {out, 1u, 0u, 1u};
    uint32_t c;
    if (v1) {
        uint16_t c16 = mflc_crc16_update(0xFFFFu, raw, blen);
        c = mflc_crc16_update(c16, &info->crc_extra, 1);
        for (size_t i = 0; i < blen; i++) {
            cobs_put(&e, raw[i]);
        }
    } else {
        /* one pass: CRC-32 and COBS of id + payload together, then the CRC (with crc_extra) through COBS */
        if (!k_crc32_ready) crc32_table_build();
        c = 0xFFFFFFFFu;
        for (size_t i = 0; i < blen; i++) {
            uint8_t b = raw[i];
            c = crc32_byte(c, b);
            cobs_put(&e, b);
        }
        c = crc32_byte(c, info->crc_extra) ^ 0xFFFFFFFFu;
    }
    for (size_t k = 0; k < tail; k++) {
        cobs_put(&e, (uint8_t)(c >> (8u * k))); /* little-endian */
    }
    out[e.code_at] = e.code;
    out[e.o++] = 0x00u;
    return (int)e.o;
}

int mflc_frame_encode(const mflc_msg_t *msg, uint8_t *out, size_t cap)
{
    return frame_encode(msg, out, cap, false);
}

int mflc_frame_encode_v1(const mflc_msg_t *msg, uint8_t *out, size_t cap)
{
    return frame_encode(msg, out, cap, true);
}

/* COBS-decodes src[0..len) into dst (dst == src allowed: the write index never overtakes the read index).
 * Returns the decoded length or -MFLC_ERROR_COBS. Byte loops: blocks are short in this protocol. */
static int cobs_decode(uint8_t *dst, const uint8_t *src, size_t len)
{
    size_t r = 0, w = 0;
    while (r < len) {
        uint8_t code = src[r++];
        if (code == 0) {
            return -MFLC_ERROR_COBS;
        }
        size_t n = (size_t)code - 1u;
        if (n > len - r) {
            return -MFLC_ERROR_COBS;
        }
        for (size_t e = r + n; r < e;) {
            dst[w++] = src[r++];
        }
        if (code != 0xFFu && r < len) {
            dst[w++] = 0;
        }
    }
    return (int)w;
}

/* Length, id, CRC-32 (with the message's crc_extra) and payload decode of a COBS-decoded frame raw[0..w). With
 * allow_v1, a frozen message of exactly its v1 length with a valid v1 CRC-16 is accepted too (*v1 = true). */
static int frame_finish(const uint8_t *raw, size_t w, mflc_msg_t *out, bool allow_v1, bool *v1)
{
    *v1 = false;
    if (w < 3u) {
        return -MFLC_ERROR_LENGTH;
    }
    const mflc_msg_info_t *info = mflc_msg_info(raw[0]);
    if (info == NULL) {
        return -MFLC_ERROR_UNKNOWN_MSG;
    }
    if (allow_v1 && info->frozen && w == 1u + info->min_len + 2u) {
        uint16_t crc = mflc_crc16_update(0xFFFFu, raw, w - 2u);
        crc = mflc_crc16_update(crc, &info->crc_extra, 1);
        if (crc == (uint16_t)(raw[w - 2u] | ((uint16_t)raw[w - 1u] << 8))) {
            *v1 = true;
            return mflc_decode_payload(raw[0], &raw[1], w - 3u, out);
        }
        /* else it may still be a v2 frame of another length: fall through */
    }
    if (w < 5u) {
        return -MFLC_ERROR_LENGTH;
    }
    if (!k_crc32_ready) crc32_table_build();
    uint32_t c = 0xFFFFFFFFu;
    for (size_t i = 0; i < w - 4u; i++) {
        c = crc32_byte(c, raw[i]);
    }
    c = crc32_byte(c, info->crc_extra);
    c ^= 0xFFFFFFFFu;
    uint32_t got = (uint32_t)raw[w - 4u] | ((uint32_t)raw[w - 3u] << 8) | ((uint32_t)raw[w - 2u] << 16) |
                   ((uint32_t)raw[w - 1u] << 24);
    if (c != got) {
        return -MFLC_ERROR_CRC;
    }
    return mflc_decode_payload(raw[0], &raw[1], w - 5u, out);
}

int mflc_frame_decode(uint8_t *buf, size_t len, mflc_msg_t *out)
{
    /* In place. */
    int w = cobs_decode(buf, buf, len);
    if (w < 0) {
        return w;
    }
    bool v1;
    return frame_finish(buf, (size_t)w, out, false, &v1);
}

int mflc_frame_decode_any(uint8_t *buf, size_t len, mflc_msg_t *out, bool *v1)
{
    int w = cobs_decode(buf, buf, len);
    if (w < 0) {
        *v1 = false;
        return w;
    }
    return frame_finish(buf, (size_t)w, out, true, v1);
}

/* Decodes src[0..len) into d->scratch (src stays intact for resynchronisation). A whole run may be a v1-framed
 * frozen message when allow_v1 (d->last_v1 tells). */
__attribute__((noinline)) static int decode_run_from(mflc_deframer_t *d, const uint8_t *src, size_t len, mflc_msg_t *out,
                                                      bool allow_v1)
{
    int w = cobs_decode(d->scratch, src, len);
    if (w < 0) {
        return w;
    }
    bool v1;
    int rc = frame_finish(d->scratch, (size_t)w, out, allow_v1, &v1);
    d->last_v1 = rc == 0 && v1;
    return rc;
}

/* Decodes d->buf[from..from+len) into d->scratch, leaving d->buf intact for resynchronisation. */
static int decode_run(mflc_deframer_t *d, size_t from, size_t len, mflc_msg_t *out, bool allow_v1)
{
    return decode_run_from(d, &d->buf[from], len, out, allow_v1);
}

void mflc_deframer_init(mflc_deframer_t *d)
{
    d->len = 0;
    d->overflow = false;
    d->last_v1 = false;
    d->frames_ok = 0;
    d->errors = 0;
    d->last_error = 0;
    d->resyncs = 0;
}

/* A known message id with a payload length it can have. */
static bool plausible(uint8_t id, size_t plen)
{
    const mflc_msg_info_t *info = mflc_msg_info(id);
    if (info == NULL || plen < info->min_len || plen > info->max_len) {
        return false;
    }
    return info->var_elem ? (plen - info->min_len) % info->var_elem == 0u : plen == info->min_len;
}

/* Garbage that arrived without a delimiter before a frame merges into it (a delimiter lost on the line merges
 * two frames). When the whole collected run does not decode, try the suffixes that are valid COBS chains ending
 * exactly at the delimiter and would decode to a known id with a length it can have, shortest first:
 * ok(k) = buf[k] != 0 && k + buf[k] <= n && ok(k + buf[k]), ok(n) = true. At most MFLC_RESYNC_TRIES CRC
 * checks, each O(n), so a bad run costs a bounded amount of work and at most 1 + MFLC_RESYNC_TRIES CRC-32
 * checks (PROTOCOL.md: residual error probability). */
static int resync_decode(mflc_deframer_t *d, size_t n, mflc_msg_t *out)
{
    int tries = 0;
    for (size_t k = n - 1; k >= 1 && tries < MFLC_RESYNC_TRIES; k--) {
        size_t j = k, w = 0;
        while (j < n && d->buf[j] != 0 && j + d->buf[j] <= n) {
            uint8_t c = d->buf[j];
            w += (size_t)c - 1u + ((c != 0xFFu && j + c < n) ? 1u : 0u); /* data bytes, and the zero a block implies */
            j += c;
        }
        if (j == n && n - k >= MFLC_FRAME_MIN_ENCODED && d->buf[k] != 1u && plausible(d->buf[k + 1], w - 5u)) {
            tries++;
            if (decode_run(d, k, n - k, out, false) == 0) {
                return 0;
            }
        }
        if (k == 1) {
            break;
        }
    }
    return -1;
}

/* A delimiter: decode what was collected (an empty frame, e.g. a leading 0x00, is just resync). */
static int deframer_end(mflc_deframer_t *d, mflc_msg_t *out)
{
    size_t len = d->len;
    bool over = d->overflow;
    d->len = 0;
    d->overflow = false;
    if (len == 0) {
        return 0;
    }
    int rc = -MFLC_ERROR_OVERSIZE;
    if (!over) {
        rc = decode_run(d, 0, len, out, true);
        if (rc < 0 && len > 5u && resync_decode(d, len, out) == 0) {
            d->resyncs++;
            rc = 0;
        }
    }
    if (rc < 0) {
        d->errors++;
        d->last_error = rc;
        return rc;
    }
    d->frames_ok++;
    return 1;
}

int mflc_deframer_push(mflc_deframer_t *d, uint8_t byte, mflc_msg_t *out)
{
    if (byte != 0) {
        if (d->len < sizeof d->buf) {
            d->buf[d->len++] = byte;
        } else {
            d->overflow = true;
        }
        return 0;
    }
    return deframer_end(d, out);
}

size_t mflc_deframer_feed(mflc_deframer_t *d, const uint8_t *bytes, size_t len, mflc_msg_t *out, int *rc)
{
    /* Find the delimiter first (a short scan), then handle the run as a whole instead of byte by byte. */
    const uint8_t *end = bytes + len, *p = bytes;
    while (p < end && *p != 0) {
        p++;
    }
    size_t run = (size_t)(p - bytes);
    if (p < end && d->len == 0 && !d->overflow && run > 0 && run <= sizeof d->buf) {
        /* a whole frame in the input (the usual case): decode it from there, without collecting it first;
         * only a frame that does not decode is collected, for deframer_end()'s resynchronisation attempts */
        if (decode_run_from(d, bytes, run, out, true) == 0) {
            d->frames_ok++;
            *rc = 1;
            return run + 1u;
        }
    }
    size_t room = sizeof d->buf - d->len;
    if (run > room) {
        d->overflow = true;
    }
    size_t keep = run > room ? room : run;
    memcpy(&d->buf[d->len], bytes, keep);
    d->len += keep;
    if (p == end) {
        *rc = 0;
        return len;
    }
    *rc = deframer_end(d, out);
    return run + 1u;
}
