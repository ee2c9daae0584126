/* test_can.c - the CAN mapping in C (firmware/core/proto/can.c) and the SLCAN line codec (slcan.c): round trips,
 * and every kind of bad input dropped and counted with the next message still decoding. */
#include <string.h>

#include "../check.h"
#include "can.h"
#include "slcan.h"

static mflc_can_frame_t frames[MFLC_CAN_MAX_FRAMES + 4];

static size_t encode(const mflc_msg_t *m, uint8_t node, uint8_t tid)
{
    static mflc_can_tx_t tx;
    int n = mflc_can_tx_begin(&tx, m, node, tid);
    CHECK(n > 0);
    size_t k = 0;
    while (mflc_can_tx_next(&tx, &frames[k])) {
        k++;
    }
    CHECK_EQ(k, (size_t)n);
    return k;
}

/* Pushes frames[0..n): returns how many messages came out (the last into *out). */
static int push_all(mflc_can_rx_t *rx, size_t n, mflc_msg_t *out)
{
    int got = 0;
    for (size_t i = 0; i < n; i++) {
        if (mflc_can_rx_push(rx, &frames[i], 0, out) == 1) {
            got++;
        }
    }
    return got;
}

static mflc_msg_t param_get(uint16_t id, uint16_t seq)
{
    mflc_msg_t m;
    memset(&m, 0, sizeof m);
    m.id = MFLC_MSG_PARAM_GET;
    m.u.param_get.param_id = id;
    m.u.param_get.seq = seq;
    return m;
}

static mflc_msg_t chunk(uint16_t len)
{
    mflc_msg_t m;
    memset(&m, 0, sizeof m);
    m.id = MFLC_MSG_TABLE_CHUNK;
    m.u.table_chunk.offset = 64;
    m.u.table_chunk.seq = 7;
    m.u.table_chunk.data_len = len;
    for (unsigned i = 0; i < len; i++) {
        m.u.table_chunk.data[i] = (uint8_t)(i * 7u + 3u);
    }
    return m;
}

static void test_ident(void)
{
    /* priority:3 | msg_id:5 | node:3, priorities from the schema: HIL before bulk */
    CHECK_EQ(mflc_can_ident(MFLC_MSG_PARAM_GET, 1), (mflc_msg_info(MFLC_MSG_PARAM_GET)->priority << 8) | (MFLC_MSG_PARAM_GET << 3) | 1);
    CHECK(mflc_can_ident(MFLC_MSG_HIL_CART, 1) < mflc_can_ident(MFLC_MSG_TABLE_CHUNK, 1));
    CHECK_EQ(mflc_can_ident(MFLC_MSG_PARAM_GET, 8), 0);
    CHECK_EQ(mflc_can_ident(0, 1), 0);
}

static void test_roundtrips(void)
{
    mflc_can_rx_t rx;
    mflc_msg_t out;
    mflc_can_rx_init(&rx, 2);
    mflc_msg_t g = param_get(29, 4242);
    CHECK_EQ(encode(&g, 2, 3), 1);
    CHECK_EQ(frames[0].len, 5); /* 4 payload bytes + tail */
    CHECK_EQ(frames[0].data[4], 0xC0 | 3);
    CHECK_EQ(push_all(&rx, 1, &out), 1);
    CHECK(out.id == MFLC_MSG_PARAM_GET && out.u.param_get.param_id == 29 && out.u.param_get.seq == 4242);

    static const uint16_t lens[] = {0, 1, 3, 32, 100, 512};
    for (unsigned k = 0; k < sizeof lens / sizeof lens[0]; k++) {
        mflc_msg_t c = chunk(lens[k]);
        size_t n = encode(&c, 2, (uint8_t)k);
        int plen = mflc_encode_payload(&c, (uint8_t[MFLC_MAX_PAYLOAD]){0}, MFLC_MAX_PAYLOAD);
        CHECK_EQ(n, plen <= 7 ? 1u : ((size_t)plen + 4u + 6u) / 7u);
        for (size_t i = 0; plen > 7 && i < n; i++) {
            CHECK_EQ(frames[i].len, 8);
            CHECK_EQ(frames[i].data[7] & 0x1F, k);
            CHECK_EQ((frames[i].data[7] >> 5) & 1, n == 1 ? 1 : (i & 1));
        }
        if (push_all(&rx, n, &out) != 1) {
            fprintf(stderr, "chunk of %u B (%d B payload, %zu frames): error %d\n", lens[k], plen, n, rx.last_error);
            CHECK(0);
        }
        CHECK(out.id == MFLC_MSG_TABLE_CHUNK && out.u.table_chunk.data_len == lens[k] &&
              memcmp(out.u.table_chunk.data, c.u.table_chunk.data, lens[k]) == 0);
    }
    CHECK_EQ(rx.errors, 0);
    CHECK_EQ(rx.messages, 7);
    /* frames for another node are ignored, not errors */
    mflc_msg_t g1 = param_get(1, 1);
    encode(&g1, 3, 0);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[0], 0, &out), 0);
    CHECK_EQ(rx.other_node, 1);
    CHECK_EQ(rx.errors, 0);
}

/* After each bad input the receiver still decodes the next message. */
static void next_decodes(mflc_can_rx_t *rx)
{
    mflc_msg_t out, c = chunk(40);
    size_t n = encode(&c, rx->node, 9);
    CHECK_EQ(push_all(rx, n, &out), 1);
    CHECK(out.id == MFLC_MSG_TABLE_CHUNK && out.u.table_chunk.data_len == 40);
}

static void test_bad_input(void)
{
    mflc_can_rx_t rx;
    mflc_msg_t out;
    mflc_can_rx_init(&rx, 1);
    mflc_can_frame_t f;

    /* unknown message id (31 is not in the schema), a known id at the wrong priority, extended and remote */
    memset(&f, 0, sizeof f);
    f.id = (7u << 8) | (31u << 3) | 1u;
    f.len = 1;
    f.data[0] = 0xC0;
    CHECK_EQ(mflc_can_rx_push(&rx, &f, 0, &out), -MFLC_ERROR_UNKNOWN_MSG);
    f.id = (uint32_t)(mflc_can_ident(MFLC_MSG_PARAM_GET, 1) ^ 0x100u);
    CHECK_EQ(mflc_can_rx_push(&rx, &f, 0, &out), -MFLC_ERROR_UNKNOWN_MSG);
    f.id = mflc_can_ident(MFLC_MSG_PARAM_GET, 1);
    f.ext = true;
    CHECK_EQ(mflc_can_rx_push(&rx, &f, 0, &out), -MFLC_ERROR_UNKNOWN_MSG);
    f.ext = false;
    f.rtr = true;
    CHECK_EQ(mflc_can_rx_push(&rx, &f, 0, &out), -MFLC_ERROR_UNKNOWN_MSG);
    CHECK_EQ(rx.unknown_id, 4);
    next_decodes(&rx);

    /* wrong DLC: PARAM_GET is 4 bytes + tail; 0 bytes has no tail */
    mflc_msg_t g = param_get(5, 6);
    encode(&g, 1, 0);
    frames[0].len = 4;
    frames[0].data[3] = 0xC0;
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[0], 0, &out), -MFLC_ERROR_LENGTH);
    frames[0].len = 0;
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[0], 0, &out), -MFLC_ERROR_LENGTH);
    CHECK_EQ(rx.bad_length, 2);
    next_decodes(&rx);

    /* a segment missing, a segment repeated, a continuation without its start */
    mflc_msg_t c = chunk(100);
    size_t n = encode(&c, 1, 4);
    CHECK(n > 4);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[0], 0, &out), 0);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[2], 0, &out), -MFLC_ERROR_STATE);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[3], 0, &out), -MFLC_ERROR_STATE); /* its transfer is gone */
    next_decodes(&rx);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[0], 0, &out), 0);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[1], 0, &out), 0);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[1], 0, &out), -MFLC_ERROR_STATE);
    next_decodes(&rx);
    CHECK_EQ(rx.out_of_order, 3);

    /* a corrupted segment: the transfer CRC */
    n = encode(&c, 1, 5);
    frames[2].data[1] ^= 0x10;
    CHECK_EQ(push_all(&rx, n, &out), 0);
    CHECK_EQ(rx.crc_errors, 1);
    CHECK_EQ(rx.last_error, -MFLC_ERROR_CRC);
    next_decodes(&rx);

    /* a header that claims more than was sent, and a transfer with more padding than one segment */
    n = encode(&c, 1, 6);
    frames[0].data[0] = (uint8_t)(frames[0].data[0] + 7u);
    CHECK_EQ(push_all(&rx, n, &out), 0);
    CHECK_EQ(rx.last_error, -MFLC_ERROR_LENGTH);
    next_decodes(&rx);
    n = encode(&c, 1, 6);
    frames[0].data[0] = (uint8_t)(frames[0].data[0] - 7u);
    CHECK_EQ(push_all(&rx, n, &out), 0);
    CHECK_EQ(rx.last_error, -MFLC_ERROR_LENGTH);
    next_decodes(&rx);

    /* reassemblies that never complete: replaced by a new start, evicted, expired */
    uint32_t ab = rx.abandoned;
    n = encode(&c, 1, 7);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[0], 100, &out), 0);
    next_decodes(&rx); /* a new start on the same identifier */
    CHECK_EQ(rx.abandoned, ab + 1);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[0], 100, &out), 0);
    CHECK_EQ(mflc_can_rx_expire(&rx, 150, 1000), 0);
    CHECK_EQ(mflc_can_rx_expire(&rx, 1200, 1000), 1);
    CHECK_EQ(rx.abandoned, ab + 2);
    CHECK_EQ(mflc_can_rx_push(&rx, &frames[1], 1200, &out), -MFLC_ERROR_STATE);
    next_decodes(&rx);
    CHECK_EQ(rx.errors, rx.unknown_id + rx.bad_length + rx.out_of_order + rx.crc_errors + rx.abandoned);
}

static void test_slcan(void)
{
    mflc_slcan_t s;
    mflc_slcan_init(&s);
    mflc_can_frame_t f, g;
    const char *cmds = "C\rS8\r\rO\r";
    int ev[8], k = 0;
    for (const char *p = cmds; *p; p++) {
        int e = mflc_slcan_push(&s, (uint8_t)*p, &f);
        if (e != MFLC_SLCAN_NONE) {
            ev[k++] = e;
        }
    }
    CHECK_EQ(k, 3);
    CHECK(ev[0] == MFLC_SLCAN_COMMAND && ev[2] == MFLC_SLCAN_COMMAND);
    CHECK(s.open && s.bitrate_code == 8 && mflc_slcan_bitrate(s.bitrate_code) == 1000000u);
    CHECK_EQ(s.reply_len, 1);

    memset(&f, 0, sizeof f);
    f.id = 0x1A9;
    f.len = 5;
    memcpy(f.data, "\x01\xAB\x00\xFF\xC3", 5);
    char line[32];
    size_t n = mflc_slcan_format(&f, line, sizeof line);
    CHECK_EQ(n, 16);
    CHECK(memcmp(line, "t1A9501AB00FFC3\r", 16) == 0);
    int e = MFLC_SLCAN_NONE;
    for (size_t i = 0; i < n; i++) {
        e = mflc_slcan_push(&s, (uint8_t)line[i], &g);
    }
    CHECK_EQ(e, MFLC_SLCAN_FRAME);
    CHECK(g.id == f.id && g.len == 5 && memcmp(g.data, f.data, 5) == 0 && !g.ext && !g.rtr);

    /* malformed: bad hex, length not the DLC's, DLC 9, id above 0x7FF, CAN FD, over-long, unknown command */
    static const char *bad[] = {"t1A9501AB00FFCG\r", "t1A9501AB00FF\r", "t1A99\r", "t8005\r",
                                "d1A9101\r", "t1A9801020304050607080910111213\r", "J\r"};
    for (unsigned i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        e = MFLC_SLCAN_NONE;
        for (const char *p = bad[i]; *p; p++) {
            e = mflc_slcan_push(&s, (uint8_t)*p, &g);
        }
        CHECK_EQ(e, MFLC_SLCAN_ERROR);
        CHECK(s.reply_len == 1 && s.reply[0] == '\a');
    }
    CHECK_EQ(s.malformed, 7);
    CHECK_EQ(s.fd_refused, 1);
    /* extended and remote frames parse (the CAN receiver refuses them) */
    e = MFLC_SLCAN_NONE;
    for (const char *p = "T01ABCDEF2AA55\r"; *p; p++) {
        e = mflc_slcan_push(&s, (uint8_t)*p, &g);
    }
    CHECK(e == MFLC_SLCAN_FRAME && g.ext && g.id == 0x1ABCDEFu && g.len == 2 && g.data[1] == 0x55);
    e = MFLC_SLCAN_NONE;
    for (const char *p = "r1233\r"; *p; p++) {
        e = mflc_slcan_push(&s, (uint8_t)*p, &g);
    }
    CHECK(e == MFLC_SLCAN_FRAME && g.rtr && g.id == 0x123 && g.len == 3);
}

int main(void)
{
    test_ident();
    test_roundtrips();
    test_bad_input();
    test_slcan();
    return CHECK_DONE();
}
