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
 * c = (c >> 8) ^ T[(c ^ b) & 0xFF] per byte: one load, two xors and a shift (the table is the one zlib uses). */
static const uint32_t k_crc32[256] = {
    0x00000000u, 0x77073096u, 0xEE0E612Cu, 0x990951BAu, 0x076DC419u, 0x706AF48Fu, 0xE963A535u, 0x9E6495A3u,
    0x0EDB8832u, 0x79DCB8A4u, 0xE0D5E91Eu, 0x97D2D988u, 0x09B64C2Bu, 0x7EB17CBDu, 0xE7B82D07u, 0x90BF1D91u,
    0x1DB71064u, 0x6AB020F2u, 0xF3B97148u, 0x84BE41DEu, 0x1ADAD47Du, 0x6DDDE4EBu, 0xF4D4B551u, 0x83D385C7u,
    0x136C9856u, 0x646BA8C0u, 0xFD62F97Au, 0x8A65C9ECu, 0x14015C4Fu, 0x63066CD9u, 0xFA0F3D63u, 0x8D080DF5u,
    0x3B6E20C8u, 0x4C69105Eu, 0xD56041E4u, 0xA2677172u, 0x3C03E4D1u, 0x4B04D447u, 0xD20D85FDu, 0xA50AB56Bu,
    0x35B5A8FAu, 0x42B2986Cu, 0xDBBBC9D6u, 0xACBCF940u, 0x32D86CE3u, 0x45DF5C75u, 0xDCD60DCFu, 0xABD13D59u,
    0x26D930ACu, 0x51DE003Au, 0xC8D75180u, 0xBFD06116u, 0x21B4F4B5u, 0x56B3C423u, 0xCFBA9599u, 0xB8BDA50Fu,
    0x2802B89Eu, 0x5F058808u, 0xC60CD9B2u, 0xB10BE924u, 0x2F6F7C87u, 0x58684C11u, 0xC1611DABu, 0xB6662D3Du,
    0x76DC4190u, 0x01DB7106u, 0x98D220BCu, 0xEFD5102Au, 0x71B18589u, 0x06B6B51Fu, 0x9FBFE4A5u, 0xE8B8D433u,
    0x7807C9A2u, 0x0F00F934u, 0x9609A88Eu, 0xE10E9818u, 0x7F6A0DBBu, 0x086D3D2Du, 0x91646C97u, 0xE6635C01u,
    0x6B6B51F4u, 0x1C6C6162u, 0x856530D8u, 0xF262004Eu, 0x6C0695EDu, 0x1B01A57Bu, 0x8208F4C1u, 0xF50FC457u,
    0x65B0D9C6u, 0x12B7E950u, 0x8BBEB8EAu, 0xFCB9887Cu, 0x62DD1DDFu, 0x15DA2D49u, 0x8CD37CF3u, 0xFBD44C65u,
    0x4DB26158u, 0x3AB551CEu, 0xA3BC0074u, 0xD4BB30E2u, 0x4ADFA541u, 0x3DD895D7u, 0xA4D1C46Du, 0xD3D6F4FBu,
    0x4369E96Au, 0x346ED9FCu, 0xAD678846u, 0xDA60B8D0u, 0x44042D73u, 0x33031DE5u, 0xAA0A4C5Fu, 0xDD0D7CC9u,
    0x5005713Cu, 0x270241AAu, 0xBE0B1010u, 0xC90C2086u, 0x5768B525u, 0x206F85B3u, 0xB966D409u, 0xCE61E49Fu,
    0x5EDEF90Eu, 0x29D9C998u, 0xB0D09822u, 0xC7D7A8B4u, 0x59B33D17u, 0x2EB40D81u, 0xB7BD5C3Bu, 0xC0BA6CADu,
    0xEDB88320u, 0x9ABFB3B6u, 0x03B6E20Cu, 0x74B1D29Au, 0xEAD54739u, 0x9DD277AFu, 0x04DB2615u, 0x73DC1683u,
    0xE3630B12u, 0x94643B84u, 0x0D6D6A3Eu, 0x7A6A5AA8u, 0xE40ECF0Bu, 0x9309FF9Du, 0x0A00AE27u, 0x7D079EB1u,
    0xF00F9344u, 0x8708A3D2u, 0x1E01F268u, 0x6906C2FEu, 0xF762575Du, 0x806567CBu, 0x196C3671u, 0x6E6B06E7u,
    0xFED41B76u, 0x89D32BE0u, 0x10DA7A5Au, 0x67DD4ACCu, 0xF9B9DF6Fu, 0x8EBEEFF9u, 0x17B7BE43u, 0x60B08ED5u,
    0xD6D6A3E8u, 0xA1D1937Eu, 0x38D8C2C4u, 0x4FDFF252u, 0xD1BB67F1u, 0xA6BC5767u, 0x3FB506DDu, 0x48B2364Bu,
    0xD80D2BDAu, 0xAF0A1B4Cu, 0x36034AF6u, 0x41047A60u, 0xDF60EFC3u, 0xA867DF55u, 0x316E8EEFu, 0x4669BE79u,
    0xCB61B38Cu, 0xBC66831Au, 0x256FD2A0u, 0x5268E236u, 0xCC0C7795u, 0xBB0B4703u, 0x220216B9u, 0x5505262Fu,
    0xC5BA3BBEu, 0xB2BD0B28u, 0x2BB45A92u, 0x5CB36A04u, 0xC2D7FFA7u, 0xB5D0CF31u, 0x2CD99E8Bu, 0x5BDEAE1Du,
    0x9B64C2B0u, 0xEC63F226u, 0x756AA39Cu, 0x026D930Au, 0x9C0906A9u, 0xEB0E363Fu, 0x72076785u, 0x05005713u,
    0x95BF4A82u, 0xE2B87A14u, 0x7BB12BAEu, 0x0CB61B38u, 0x92D28E9Bu, 0xE5D5BE0Du, 0x7CDCEFB7u, 0x0BDBDF21u,
    0x86D3D2D4u, 0xF1D4E242u, 0x68DDB3F8u, 0x1FDA836Eu, 0x81BE16CDu, 0xF6B9265Bu, 0x6FB077E1u, 0x18B74777u,
    0x88085AE6u, 0xFF0F6A70u, 0x66063BCAu, 0x11010B5Cu, 0x8F659EFFu, 0xF862AE69u, 0x616BFFD3u, 0x166CCF45u,
    0xA00AE278u, 0xD70DD2EEu, 0x4E048354u, 0x3903B3C2u, 0xA7672661u, 0xD06016F7u, 0x4969474Du, 0x3E6E77DBu,
    0xAED16A4Au, 0xD9D65ADCu, 0x40DF0B66u, 0x37D83BF0u, 0xA9BCAE53u, 0xDEBB9EC5u, 0x47B2CF7Fu, 0x30B5FFE9u,
    0xBDBDF21Cu, 0xCABAC28Au, 0x53B39330u, 0x24B4A3A6u, 0xBAD03605u, 0xCDD70693u, 0x54DE5729u, 0x23D967BFu,
    0xB3667A2Eu, 0xC4614AB8u, 0x5D681B02u, 0x2A6F2B94u, 0xB40BBE37u, 0xC30C8EA1u, 0x5A05DF1Bu, 0x2D02EF8Du,
};

static inline __attribute__((always_inline)) uint32_t crc32_byte(uint32_t c, uint8_t b)
{
    return (c >> 8) ^ k_crc32[(uint8_t)(c ^ b)];
}

uint32_t mflc_crc32_update(uint32_t crc, const uint8_t *data, size_t len)
{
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
