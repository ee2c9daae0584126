/* frame.c - COBS framing and CRC-16/MCRF4XX with per-message schema fingerprint (see frame.h). */
#include "frame.h"

#include <string.h>

uint16_t mflc_crc16_update(uint16_t crc, const uint8_t *data, size_t len)
{
    for (size_t i = 0; i < len; i++) {
        /* X.25 accumulate: tmp = b ^ lo(crc); tmp ^= tmp << 4; crc = hi(crc) ^ tmp<<8 ^ tmp<<3 ^ tmp>>4 */
        uint8_t tmp = (uint8_t)(data[i] ^ (uint8_t)(crc & 0xFFu));
        tmp = (uint8_t)(tmp ^ (uint8_t)(tmp << 4));
        crc = (uint16_t)((crc >> 8) ^ ((uint16_t)tmp << 8) ^ ((uint16_t)tmp << 3) ^ ((uint16_t)tmp >> 4));
    }
    return crc;
}

int mflc_frame_encode(const mflc_msg_t *msg, uint8_t *out, size_t cap)
{
    const mflc_msg_info_t *info = mflc_msg_info(msg->id);
    if (info == NULL) {
        return -MFLC_ERROR_UNKNOWN_MSG;
    }
    uint8_t raw[MFLC_FRAME_MAX_RAW];
    raw[0] = msg->id;
    int n = mflc_encode_payload(msg, &raw[1], MFLC_MAX_PAYLOAD);
    if (n < 0) {
        return n;
    }
    size_t rlen = 1u + (size_t)n;
    uint16_t crc = mflc_crc16_update(0xFFFFu, raw, rlen);
    crc = mflc_crc16_update(crc, &info->crc_extra, 1);
    raw[rlen++] = (uint8_t)(crc & 0xFFu);
    raw[rlen++] = (uint8_t)(crc >> 8);

    /* COBS: each block is a code byte (distance to the next zero, 0xFF = 254 data bytes, no zero) + data. */
    size_t worst = rlen + rlen / 254u + 2u;
    if (cap < worst) {
        return -MFLC_ERROR_NOSPACE;
    }
    size_t o = 1, code_at = 0;
    uint8_t code = 1;
    for (size_t i = 0; i < rlen; i++) {
        if (raw[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = raw[i];
            code++;
            if (code == 0xFFu) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    out[o++] = 0x00u;
    return (int)o;
}

int mflc_frame_decode(uint8_t *buf, size_t len, mflc_msg_t *out)
{
    /* In-place COBS decode: the write index never overtakes the read index. */
    size_t r = 0, w = 0;
    while (r < len) {
        uint8_t code = buf[r++];
        if (code == 0) {
            return -MFLC_ERROR_COBS;
        }
        size_t n = (size_t)code - 1u;
        if (n > len - r) {
            return -MFLC_ERROR_COBS;
        }
        memmove(&buf[w], &buf[r], n);
        w += n;
        r += n;
        if (code != 0xFFu && r < len) {
            buf[w++] = 0;
        }
    }
    if (w < 3u) {
        return -MFLC_ERROR_LENGTH;
    }
    const mflc_msg_info_t *info = mflc_msg_info(buf[0]);
    if (info == NULL) {
        return -MFLC_ERROR_UNKNOWN_MSG;
    }
    size_t plen = w - 3u;
    uint16_t crc = mflc_crc16_update(0xFFFFu, buf, w - 2u);
    crc = mflc_crc16_update(crc, &info->crc_extra, 1);
    uint16_t got = (uint16_t)(buf[w - 2u] | ((uint16_t)buf[w - 1u] << 8));
    if (crc != got) {
        return -MFLC_ERROR_CRC;
    }
    return mflc_decode_payload(buf[0], &buf[1], plen, out);
}

void mflc_deframer_init(mflc_deframer_t *d)
{
    d->len = 0;
    d->overflow = false;
    d->frames_ok = 0;
    d->errors = 0;
    d->last_error = 0;
    d->resyncs = 0;
}

/* Garbage that arrived without a delimiter before a frame merges into it. When the whole collected run does
 * not decode, try the suffixes that are valid COBS chains ending exactly at the delimiter, shortest first:
 * ok(k) = buf[k] != 0 && k + buf[k] <= n && ok(k + buf[k]), ok(n) = true. At most MFLC_RESYNC_TRIES
 * attempts, each O(n), so a bad frame costs a bounded amount of work. */
#define MFLC_RESYNC_TRIES 16
static int resync_decode(mflc_deframer_t *d, size_t n, mflc_msg_t *out)
{
    int tries = 0;
    for (size_t k = n - 1; k >= 1 && tries < MFLC_RESYNC_TRIES; k--) {
        size_t j = k;
        while (j < n && d->buf[j] != 0 && j + d->buf[j] <= n) {
            j += d->buf[j];
        }
        if (j == n) {
            size_t len = n - k;
            memcpy(d->scratch, &d->buf[k], len);
            tries++;
            if (mflc_frame_decode(d->scratch, len, out) == 0) {
                return 0;
            }
        }
        if (k == 1) {
            break;
        }
    }
    return -1;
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
    /* Delimiter: decode what was collected (an empty frame, e.g. a leading 0x00, is just resync). */
    size_t len = d->len;
    bool over = d->overflow;
    d->len = 0;
    d->overflow = false;
    if (len == 0) {
        return 0;
    }
    int rc = -MFLC_ERROR_OVERSIZE;
    if (!over) {
        memcpy(d->scratch, d->buf, len);
        rc = mflc_frame_decode(d->scratch, len, out);
        if (rc < 0 && len > 3u && resync_decode(d, len, out) == 0) {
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
