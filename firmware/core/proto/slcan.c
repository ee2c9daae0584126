/* slcan.c - SLCAN line codec (see slcan.h). */
#include "slcan.h"

#include <string.h>

void mflc_slcan_init(mflc_slcan_t *s)
{
    memset(s, 0, sizeof *s);
    s->bitrate_code = -1;
}

uint32_t mflc_slcan_bitrate(int code)
{
    static const uint32_t rates[] = {10000u, 20000u, 50000u, 100000u, 125000u, 250000u, 500000u, 750000u, 1000000u,
                                     83300u};
    return code >= 0 && code < (int)(sizeof rates / sizeof rates[0]) ? rates[code] : 0u;
}

static int hexval(char c)
{
    if (c >= '0' && c <= '9') {
        return c - '0';
    }
    if (c >= 'A' && c <= 'F') {
        return c - 'A' + 10;
    }
    if (c >= 'a' && c <= 'f') {
        return c - 'a' + 10;
    }
    return -1;
}

/* n hex digits at p into *v; false on a non-hex digit. */
static bool hexn(const char *p, unsigned n, uint32_t *v)
{
    uint32_t x = 0;
    for (unsigned i = 0; i < n; i++) {
        int h = hexval(p[i]);
        if (h < 0) {
            return false;
        }
        x = (x << 4) | (uint32_t)h;
    }
    *v = x;
    return true;
}

static int reply(mflc_slcan_t *s, const char *text, int ev)
{
    size_t n = strlen(text);
    memcpy(s->reply, text, n);
    s->reply_len = (uint8_t)n;
    return ev;
}

static int refuse(mflc_slcan_t *s)
{
    s->malformed++;
    return reply(s, "\a", MFLC_SLCAN_ERROR);
}

/* A frame line (t, T, r, R) of n characters. */
static int parse_frame(mflc_slcan_t *s, const char *l, unsigned n, mflc_can_frame_t *f)
{
    bool ext = l[0] == 'T' || l[0] == 'R', rtr = l[0] == 'r' || l[0] == 'R';
    unsigned idn = ext ? 8u : 3u;
    uint32_t id, dlc;
    if (n < 1u + idn + 1u || !hexn(l + 1, idn, &id) || !hexn(l + 1 + idn, 1, &dlc) || dlc > MFLC_CAN_MTU) {
        return refuse(s);
    }
    if ((!ext && id > 0x7FFu) || (ext && id > 0x1FFFFFFFu)) {
        return refuse(s);
    }
    unsigned want = 1u + idn + 1u + (rtr ? 0u : 2u * dlc);
    if (n != want) {
        return refuse(s);
    }
    memset(f, 0, sizeof *f);
    f->id = id;
    f->ext = ext;
    f->rtr = rtr;
    f->len = (uint8_t)dlc;
    for (unsigned i = 0; !rtr && i < dlc; i++) {
        uint32_t b;
        if (!hexn(l + 2u + idn + 2u * i, 2, &b)) {
            return refuse(s);
        }
        f->data[i] = (uint8_t)b;
    }
    s->reply_len = 0;
    return MFLC_SLCAN_FRAME;
}

static int handle_line(mflc_slcan_t *s, mflc_can_frame_t *f)
{
    const char *l = s->line;
    unsigned n = s->len;
    s->lines++;
    if (n == 0u) {
        s->reply_len = 0;
        return MFLC_SLCAN_NONE;
    }
    switch (l[0]) {
    case 't':
    case 'T':
    case 'r':
    case 'R':
        return parse_frame(s, l, n, f);
    case 'd':
    case 'D':
    case 'b':
    case 'B':
        s->fd_refused++;
        return refuse(s);
    case 'O':
    case 'L':
        if (n != 1u) {
            return refuse(s);
        }
        s->open = true;
        s->listen_only = l[0] == 'L';
        return reply(s, "\r", MFLC_SLCAN_COMMAND);
    case 'C':
        if (n != 1u) {
            return refuse(s);
        }
        s->open = false;
        return reply(s, "\r", MFLC_SLCAN_COMMAND);
    case 'S':
        if (n != 2u || mflc_slcan_bitrate(l[1] - '0') == 0u) {
            return refuse(s);
        }
        s->bitrate_code = (int8_t)(l[1] - '0');
        return reply(s, "\r", MFLC_SLCAN_COMMAND);
    case 's': {
        uint32_t v;
        return n == 5u && hexn(l + 1, 4, &v) ? reply(s, "\r", MFLC_SLCAN_COMMAND) : refuse(s);
    }
    case 'M':
    case 'm': {
        uint32_t v;
        return n == 9u && hexn(l + 1, 8, &v) ? reply(s, "\r", MFLC_SLCAN_COMMAND) : refuse(s);
    }
    case 'Z':
    case 'X':
    case 'Q':
        return n == 2u ? reply(s, "\r", MFLC_SLCAN_COMMAND) : refuse(s);
    case 'V':
        return n == 1u ? reply(s, "V1013\r", MFLC_SLCAN_COMMAND) : refuse(s);
    case 'v':
        return n == 1u ? reply(s, "v0100\r", MFLC_SLCAN_COMMAND) : refuse(s);
    case 'N':
        return n == 1u ? reply(s, "NMFLC\r", MFLC_SLCAN_COMMAND) : refuse(s);
    case 'F':
        return n == 1u ? reply(s, s->malformed ? "F08\r" : "F00\r", MFLC_SLCAN_COMMAND) : refuse(s);
    default:
        return refuse(s);
    }
}

int mflc_slcan_push(mflc_slcan_t *s, uint8_t byte, mflc_can_frame_t *f)
{
    if (byte == '\n') {
        return MFLC_SLCAN_NONE;
    }
    if (byte == '\r') {
        bool over = s->overflow;
        s->overflow = false;
        int ev = over ? refuse(s) : handle_line(s, f);
        s->len = 0;
        return ev;
    }
    if (s->len >= sizeof s->line) {
        s->overflow = true; /* refused whole at its '\r' */
        return MFLC_SLCAN_NONE;
    }
    s->line[s->len++] = (char)byte;
    return MFLC_SLCAN_NONE;
}

size_t mflc_slcan_format(const mflc_can_frame_t *f, char *out, size_t cap)
{
    static const char hex[] = "0123456789ABCDEF";
    unsigned idn = f->ext ? 8u : 3u;
    if (f->len > MFLC_CAN_MTU) {
        return 0;
    }
    size_t need = 1u + idn + 1u + (f->rtr ? 0u : 2u * f->len) + 1u;
    if (need > cap) {
        return 0;
    }
    size_t o = 0;
    out[o++] = f->rtr ? (f->ext ? 'R' : 'r') : (f->ext ? 'T' : 't');
    uint32_t id = f->id;
    for (unsigned i = 0; i < idn; i++) {
        out[o++] = hex[(id >> (4u * (idn - 1u - i))) & 0xFu];
    }
    out[o++] = (char)('0' + f->len);
    for (unsigned i = 0; !f->rtr && i < f->len; i++) {
        out[o++] = hex[f->data[i] >> 4];
        out[o++] = hex[f->data[i] & 0xFu];
    }
    out[o++] = '\r';
    return o;
}
