/* test_app.c - the application layer of protocol v2 on a fake port: the handshake (v1 peers too), requests in
 * order and each executed once, gaps refused, idempotent lockstep ticks, the experience ring, Q updates around a
 * table transfer, idempotent configuration, frames lost on the line, and the failsafe's clock bound. */
#include <string.h>

#include "app_internal.h"
#include "check.h"
#include "crc32.h"
#include "fake_port.h"
#include "port.h"

static app_t A;
static mflc_msg_t got[512];
static uint8_t got_v1[512];
static size_t n_got;

static bool use_can; /* the app's link is CAN frames (app_use_can): messages go and come as CAN frames */

static void feed_msg(const mflc_msg_t *m)
{
    if (use_can) {
        static mflc_can_tx_t tx;
        static uint8_t tid;
        mflc_can_frame_t cf;
        CHECK(mflc_can_tx_begin(&tx, m, 1, ++tid) > 0);
        while (mflc_can_tx_next(&tx, &cf)) {
            app_feed_can(&A, &cf);
        }
        return;
    }
    static uint8_t f[MFLC_FRAME_MAX_ENCODED];
    int n = mflc_frame_encode(m, f, sizeof f);
    CHECK(n > 0);
    app_feed(&A, f, (size_t)n);
}

/* What the app answered since the last call. */
static size_t replies(void)
{
    if (use_can) {
        CHECK_EQ(fake_out_len, 0); /* nothing on the byte link */
        memset(got_v1, 0, sizeof got_v1);
        n_got = fake_can_take(got, sizeof got / sizeof got[0], 1);
        return n_got;
    }
    n_got = fake_take(got, got_v1, sizeof got / sizeof got[0]);
    return n_got;
}

/* The last reply of message id `id`, or NULL. */
static const mflc_msg_t *reply(uint8_t id)
{
    for (size_t i = n_got; i-- > 0;) {
        if (got[i].id == id) return &got[i];
    }
    return NULL;
}

/* Two messages are the same if their payloads encode to the same bytes (structs hold stale tail bytes). */
static bool same(const mflc_msg_t *a, const mflc_msg_t *b)
{
    static uint8_t pa[MFLC_MAX_PAYLOAD], pb[MFLC_MAX_PAYLOAD];
    int na = mflc_encode_payload(a, pa, sizeof pa), nb = mflc_encode_payload(b, pb, sizeof pb);
    return a->id == b->id && na > 0 && na == nb && memcmp(pa, pb, (size_t)na) == 0;
}

static size_t count(uint8_t id)
{
    size_t k = 0;
    for (size_t i = 0; i < n_got; i++) k += got[i].id == id;
    return k;
}

static mflc_msg_t msg(uint8_t id)
{
    mflc_msg_t m;
    memset(&m, 0, sizeof m);
    m.id = id;
    return m;
}

static void hello(uint32_t nonce)
{
    mflc_msg_t m = msg(MFLC_MSG_HELLO);
    m.u.hello.protocol_version = MFLC_PROTOCOL_VERSION;
    m.u.hello.schema_hash = MFLC_SCHEMA_HASH;
    m.u.hello.nonce = nonce;
    feed_msg(&m);
}

static uint16_t seq_now;

static void param_set(uint16_t id, int32_t value, uint16_t seq)
{
    mflc_msg_t m = msg(MFLC_MSG_PARAM_SET);
    m.u.param_set.param_id = id;
    m.u.param_set.value = value;
    m.u.param_set.seq = seq;
    feed_msg(&m);
}

static void mode(uint8_t md, uint8_t policy, uint32_t seed, uint16_t seq)
{
    mflc_msg_t m = msg(MFLC_MSG_MODE);
    m.u.mode.mode = md;
    m.u.mode.policy = policy;
    m.u.mode.seed = seed;
    m.u.mode.seq = seq;
    feed_msg(&m);
}

static void cart(uint16_t tick, int16_t x, int16_t theta, int16_t omega, uint16_t seq)
{
    mflc_msg_t m = msg(MFLC_MSG_HIL_CART);
    m.u.hil_cart.tick = tick;
    m.u.hil_cart.x = x;
    m.u.hil_cart.theta = theta;
    m.u.hil_cart.omega = omega;
    m.u.hil_cart.seq = seq;
    feed_msg(&m);
}

/* A fresh firmware, paired, with long failsafe timeouts and no telemetry (seq 1, 2 used). */
static void fresh(void)
{
    app_init(&A);
    fake_clear();
    hello(0x1234u);
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 100000, 1);
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 0, 2);
    seq_now = 2;
    replies();
}

/* ------------------------------------------------------------------------------------------ tests */

static void test_handshake_and_v1_peer(void)
{
    app_init(&A);
    fake_clear();
    /* a peer of protocol v1: its HELLO in v1 framing is answered in v1 framing, and nothing else changes */
    mflc_msg_t h = msg(MFLC_MSG_HELLO);
    h.u.hello.protocol_version = 1;
    h.u.hello.schema_hash = 0x2F937DF4u;
    h.u.hello.nonce = 77;
    uint8_t f[64];
    int n = mflc_frame_encode_v1(&h, f, sizeof f);
    app_feed(&A, f, (size_t)n);
    CHECK_EQ(replies(), 2);
    CHECK(got[0].id == MFLC_MSG_ERROR && got_v1[0] && got[0].u.error.code == MFLC_ERROR_VERSION);
    CHECK(got[1].id == MFLC_MSG_HELLO_ACK && got_v1[1] && got[1].u.hello_ack.protocol_version == MFLC_PROTOCOL_VERSION);
    CHECK_EQ(got[1].u.hello_ack.nonce, 77);
    CHECK(!A.paired);
    /* a v2 host pairs; a v1 HELLO meanwhile does not unpair it */
    hello(99);
    CHECK_EQ(replies(), 1);
    CHECK(got[0].id == MFLC_MSG_HELLO_ACK && !got_v1[0]);
    app_feed(&A, f, (size_t)n);
    replies();
    CHECK(A.paired);
    /* requests of the session; the same HELLO again (a repeat) keeps the session's sequence */
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 0, 1);
    hello(99);
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 1000, 2);
    replies();
    const mflc_msg_t *v = reply(MFLC_MSG_PARAM_VALUE);
    CHECK(v != NULL && v->u.param_value.seq == 2 && v->u.param_value.value == 1000);
    /* a new nonce: a new session, sequence ids from 1 again */
    hello(100);
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 2000, 1);
    replies();
    v = reply(MFLC_MSG_PARAM_VALUE);
    CHECK(v != NULL && v->u.param_value.seq == 1 && v->u.param_value.value == 2000);
    /* another schema: refused, and unpaired */
    mflc_msg_t bad = msg(MFLC_MSG_HELLO);
    bad.u.hello.protocol_version = MFLC_PROTOCOL_VERSION;
    bad.u.hello.schema_hash = MFLC_SCHEMA_HASH ^ 1u;
    bad.u.hello.nonce = 5;
    feed_msg(&bad);
    replies();
    CHECK(reply(MFLC_MSG_ERROR) != NULL && reply(MFLC_MSG_HELLO_ACK) != NULL && !A.paired);
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 3000, 2);
    replies();
    CHECK(reply(MFLC_MSG_ERROR) != NULL && reply(MFLC_MSG_ERROR)->u.error.code == MFLC_ERROR_VERSION);
}

static void test_requests_in_order_once(void)
{
    fresh();
    /* a gap: seq 4 before 3 is refused, not executed */
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 4444, 4);
    replies();
    const mflc_msg_t *ack = reply(MFLC_MSG_ACK);
    CHECK(ack != NULL && ack->u.ack.code == MFLC_ERROR_SEQUENCE && ack->u.ack.detail == 3 && ack->u.ack.seq == 4);
    CHECK_EQ(app_param(&A, MFLC_PARAM_FAILSAFE_TICKS), 100000);
    /* once per round: the next frame of the same round is refused silently, a resent round again */
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 5, 5);
    CHECK_EQ(replies(), 0);
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 4444, 4);
    CHECK_EQ(replies(), 1);
    /* the host sends again from 3 */
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 3333, 3);
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 4444, 4);
    replies();
    CHECK_EQ(count(MFLC_MSG_PARAM_VALUE), 2);
    CHECK_EQ(app_param(&A, MFLC_PARAM_FAILSAFE_TICKS), 4444);
    /* a repeated MODE is answered, not executed again: the PRNG is not reseeded */
    mode(MFLC_MODE_LOCKSTEP, MFLC_POLICY_ROULETTE, 42, 5);
    replies();
    CHECK(reply(MFLC_MSG_HEARTBEAT) != NULL && reply(MFLC_MSG_HEARTBEAT)->u.heartbeat.seq == 5);
    uint64_t state = A.policy.rng.state;
    (void)!pcg32_next(&A.policy.rng);
    uint64_t advanced = A.policy.rng.state;
    CHECK(advanced != state);
    mode(MFLC_MODE_LOCKSTEP, MFLC_POLICY_ROULETTE, 42, 5);
    replies();
    CHECK_EQ(count(MFLC_MSG_HEARTBEAT), 1);
    CHECK(A.policy.rng.state == advanced);
    /* the sequence wraps and skips 0: 0xFFFF, then 1 (v2's first full chapter-2 run stalled here at 65,536) */
    A.link.rx_seq = 0xFFFEu;
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 7, 0xFFFFu);
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 8, 1);
    replies();
    CHECK_EQ(count(MFLC_MSG_PARAM_VALUE), 2);
    CHECK_EQ(app_param(&A, MFLC_PARAM_TELEMETRY_TICKS), 8);
    A.link.rx_seq = 5;
    /* a refused request is refused again when repeated, with the same code */
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 0, 6); /* out of range */
    replies();
    CHECK(reply(MFLC_MSG_ACK) != NULL && reply(MFLC_MSG_ACK)->u.ack.code == MFLC_ERROR_RANGE);
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 0, 6);
    replies();
    CHECK(reply(MFLC_MSG_ACK) != NULL && reply(MFLC_MSG_ACK)->u.ack.code == MFLC_ERROR_RANGE &&
          reply(MFLC_MSG_ACK)->u.ack.seq == 6);
}

static void test_idempotent_ticks(void)
{
    fresh();
    mode(MFLC_MODE_LOCKSTEP, MFLC_POLICY_ROULETTE, 7, 3);
    replies();
    /* ticks 1..5: the swing section near the bottom */
    for (uint16_t t = 1; t <= 5; t++) {
        cart(t, 0, 31000, 1000, 3);
        CHECK_EQ(replies(), 1);
    }
    uint32_t ticks = A.tick;
    cart(6, 100, 30000, 2000, 3);
    replies();
    mflc_act_cart_t first = reply(MFLC_MSG_ACT_CART)->u.act_cart;
    CHECK_EQ(A.tick, ticks + 1);
    /* the same frame again: the same answer from the kept frame, no tick */
    uint8_t kept[APP_ACT_FRAME_MAX];
    memcpy(kept, A.link.act_frame, A.link.act_len);
    cart(6, 100, 30000, 2000, 3);
    CHECK_EQ(A.tick, ticks + 1);
    CHECK_EQ(fake_out_len, A.link.act_len);
    CHECK(memcmp(fake_out, kept, A.link.act_len) == 0);
    replies();
    CHECK(reply(MFLC_MSG_ACT_CART)->u.act_cart.volts == first.volts && reply(MFLC_MSG_ACT_CART)->u.act_cart.tick == 6 &&
          reply(MFLC_MSG_ACT_CART)->u.act_cart.flags == first.flags);
    /* a late copy of an older tick is ignored */
    cart(4, 0, 31000, 1000, 3);
    CHECK_EQ(replies(), 0);
    CHECK_EQ(A.tick, ticks + 1);
    /* a sensor frame after a lost request: refused (ACK SEQUENCE), no tick; after the request it runs */
    cart(7, 0, 31000, 1000, 4);
    replies();
    CHECK(reply(MFLC_MSG_ACK) != NULL && reply(MFLC_MSG_ACK)->u.ack.code == MFLC_ERROR_SEQUENCE);
    CHECK_EQ(A.tick, ticks + 1);
    param_set(MFLC_PARAM_D1_SWING_KP, app_param(&A, MFLC_PARAM_D1_SWING_KP), 4);
    cart(7, 0, 31000, 1000, 4);
    replies();
    CHECK(reply(MFLC_MSG_PARAM_VALUE) != NULL && reply(MFLC_MSG_ACT_CART) != NULL);
    CHECK_EQ(A.tick, ticks + 2);
    /* after a request, any tick number starts a new epoch (a host that restarted its counter) */
    param_set(MFLC_PARAM_D1_SWING_KP, app_param(&A, MFLC_PARAM_D1_SWING_KP), 5);
    cart(1, 0, 31000, 1000, 5);
    replies();
    CHECK(reply(MFLC_MSG_ACT_CART) != NULL && reply(MFLC_MSG_ACT_CART)->u.act_cart.tick == 1);
}

/* D1 ticks that take decisions (a renewal every tick at most 2 ticks apart): records stream, are sequenced, and
 * EXP_REQUEST sends them again from the ring. */
static void test_experience_ring(void)
{
    fresh();
    param_set(MFLC_PARAM_D1_RENEW_TICKS, 1 | 2 << 16, 3);
    param_set(MFLC_PARAM_D1_RENEWAL_LIMIT, 0, 4);
    mode(MFLC_MODE_LOCKSTEP, MFLC_POLICY_ROULETTE, 7, 5);
    replies();
    static mflc_msg_t seen[64];
    size_t n_seen = 0;
    for (uint16_t t = 1; t <= 60 && n_seen < 40; t++) {
        cart(t, (int16_t)(t * 50), (int16_t)(t % 2 ? 31000 : -31000), (int16_t)(t * 300 - 9000), 5);
        replies();
        for (size_t i = 0; i < n_got; i++) {
            if (got[i].id == MFLC_MSG_EXPERIENCE) {
                CHECK_EQ(got[i].u.experience.seq, n_seen);
                seen[n_seen++] = got[i];
            }
            if (got[i].id == MFLC_MSG_ACT_CART) CHECK_EQ(got[i].u.act_cart.exp_seq, (uint8_t)n_seen);
        }
    }
    CHECK(n_seen >= 20);
    /* the last 16 again */
    mflc_msg_t r = msg(MFLC_MSG_EXP_REQUEST);
    r.u.exp_request.from_seq = (uint16_t)(n_seen - 16u);
    r.u.exp_request.seq = 6;
    feed_msg(&r);
    replies();
    CHECK_EQ(count(MFLC_MSG_EXPERIENCE), 16);
    for (size_t i = 0; i < 16; i++) {
        CHECK(same(&got[i], &seen[n_seen - 16 + i]));
    }
    CHECK(got[16].id == MFLC_MSG_ACK && got[16].u.ack.code == MFLC_ERROR_OK && got[16].u.ack.detail == n_seen);
    /* older than the ring: refused with the oldest kept */
    r.u.exp_request.from_seq = (uint16_t)(n_seen - 17u);
    r.u.exp_request.seq = 7;
    feed_msg(&r);
    replies();
    CHECK(n_got == 1 && got[0].id == MFLC_MSG_ACK && got[0].u.ack.code == MFLC_ERROR_RANGE &&
          got[0].u.ack.detail == n_seen - 16);
}

/* D1 table image of the default axes (165 x 9), entry (s, a) = seed + 7 s - 3 a. */
static void d1_image(uint8_t *img, int seed)
{
    for (unsigned i = 0; i < 165u * 9u; i++) {
        uint16_t v = (uint16_t)(int16_t)(seed + 7 * (int)(i / 9u) - 3 * (int)(i % 9u));
        img[2 * i] = (uint8_t)v;
        img[2 * i + 1] = (uint8_t)(v >> 8);
    }
}

static void push(const uint8_t *img, uint32_t version, uint16_t seq, bool commit)
{
    mflc_msg_t b = msg(MFLC_MSG_TABLE_BEGIN);
    b.u.table_begin.version = version;
    b.u.table_begin.n_states = 165;
    b.u.table_begin.n_actions = 9;
    b.u.table_begin.frac_bits = 12;
    b.u.table_begin.disc_hash = A.disc_hash[0];
    b.u.table_begin.size = 2970;
    b.u.table_begin.crc32 = crc32_compute(img, 2970);
    b.u.table_begin.seq = seq;
    feed_msg(&b);
    for (uint32_t off = 0; off < 2970u; off += 64u) {
        mflc_msg_t c = msg(MFLC_MSG_TABLE_CHUNK);
        c.u.table_chunk.offset = off;
        c.u.table_chunk.seq = seq;
        c.u.table_chunk.data_len = (uint16_t)(2970u - off < 64u ? 2970u - off : 64u);
        memcpy(c.u.table_chunk.data, img + off, c.u.table_chunk.data_len);
        feed_msg(&c);
    }
    if (commit) {
        mflc_msg_t k = msg(MFLC_MSG_TABLE_COMMIT);
        k.u.table_commit.seq = (uint16_t)(seq + 1u);
        feed_msg(&k);
    }
}

static const mflc_table_status_t *query(uint16_t seq)
{
    mflc_msg_t q = msg(MFLC_MSG_TABLE_QUERY);
    q.u.table_query.seq = seq;
    feed_msg(&q);
    replies();
    const mflc_msg_t *st = reply(MFLC_MSG_TABLE_STATUS);
    CHECK(st != NULL && st->u.table_status.seq == seq);
    return st ? &st->u.table_status : NULL;
}

static void q_update(uint32_t s, uint16_t a, int16_t v, uint16_t seq)
{
    mflc_msg_t q = msg(MFLC_MSG_Q_UPDATE);
    q.u.q_update.state = s;
    q.u.q_update.action = a;
    q.u.q_update.value = v;
    q.u.q_update.seq = seq;
    feed_msg(&q);
}

static void test_tables_and_updates(void)
{
    fresh();
    static uint8_t img[2970];
    d1_image(img, 100);
    push(img, 1, 3, true); /* seq 3 begin, 4 commit */
    replies();
    const mflc_msg_t *st = reply(MFLC_MSG_TABLE_STATUS);
    CHECK(st != NULL && st->u.table_status.state == MFLC_TABLE_STATE_READY && st->u.table_status.seq == 4);
    /* a Q update between COMMIT and the tick boundary is not lost: it reaches the new table */
    q_update(10, 2, -777, 5);
    cart(1, 0, 31000, 0, 5); /* IDLE still: the tick answers with a safe output and swaps */
    replies();
    int16_t v = 0;
    CHECK_EQ(qtable_get(&A.store[0], 10, 2, &v), MFLC_OK);
    CHECK_EQ(v, -777);
    img[2 * (10 * 9 + 2)] = (uint8_t)(uint16_t)-777;
    img[2 * (10 * 9 + 2) + 1] = (uint8_t)((uint16_t)-777 >> 8);
    const mflc_table_status_t *ts = query(6);
    CHECK(ts != NULL && ts->active_version == 1 && ts->active_crc32 == crc32_compute(img, 2970) && ts->updates == 1);
    /* a repeated TABLE_BEGIN does not restart the reception */
    static uint8_t img2[2970];
    d1_image(img2, 200);
    push(img2, 2, 7, false);
    mflc_msg_t again = msg(MFLC_MSG_TABLE_BEGIN);
    again.u.table_begin.seq = 7; /* the same seq: answered, not executed */
    feed_msg(&again);
    replies();
    ts = query(8);
    CHECK(ts != NULL && ts->state == MFLC_TABLE_STATE_RECEIVING && ts->missing == 0);
    /* a chunk of another transfer (a late copy) is ignored */
    mflc_msg_t late = msg(MFLC_MSG_TABLE_CHUNK);
    late.u.table_chunk.offset = 0;
    late.u.table_chunk.seq = 3;
    late.u.table_chunk.data_len = 64;
    feed_msg(&late);
    CHECK_EQ(replies(), 0);
    mflc_msg_t k = msg(MFLC_MSG_TABLE_COMMIT);
    k.u.table_commit.seq = 9;
    feed_msg(&k);
    replies();
    CHECK(reply(MFLC_MSG_TABLE_STATUS) != NULL && reply(MFLC_MSG_TABLE_STATUS)->u.table_status.state == MFLC_TABLE_STATE_READY);
    cart(2, 0, 31000, 0, 9);
    replies();
    ts = query(10);
    CHECK(ts != NULL && ts->active_version == 2 && ts->active_crc32 == crc32_compute(img2, 2970));
    /* the content CRC is the table the next tick uses: pending updates count */
    q_update(0, 0, 5, 11);
    img2[0] = 5;
    img2[1] = 0;
    ts = query(12);
    CHECK(ts != NULL && ts->active_crc32 == crc32_compute(img2, 2970));
    /* configuration is idempotent: every parameter set to its value keeps the table and its version */
    uint16_t s = 13;
    for (unsigned i = 0; i < MFLC_PARAM_COUNT; i++) param_set(mflc_params[i].id, A.params[i], s++);
    replies();
    CHECK_EQ(count(MFLC_MSG_PARAM_VALUE), MFLC_PARAM_COUNT);
    ts = query(s++);
    CHECK(ts != NULL && ts->active_version == 2 && ts->active_crc32 == crc32_compute(img2, 2970));
    /* a controller gain changes nothing in the table either */
    param_set(MFLC_PARAM_D1_SWING_KP, app_param(&A, MFLC_PARAM_D1_SWING_KP) + 65536, s++);
    param_set(MFLC_PARAM_D1_SWING_KP, 90 * 65536, s++);
    ts = query(s++);
    CHECK(ts != NULL && ts->active_version == 2);
    /* a refused axis (d1_dx_min above d1_dx_max: no discretisation) is answered RANGE and loses nothing: the
     * rollback keeps the host's table (found by the fuzzer: it used to put back the built-in table) */
    uint16_t refused = s;
    param_set(MFLC_PARAM_D1_DX_MIN, 41722, s++);
    replies();
    CHECK(reply(MFLC_MSG_ACK) != NULL && reply(MFLC_MSG_ACK)->u.ack.seq == refused &&
          reply(MFLC_MSG_ACK)->u.ack.code == MFLC_ERROR_RANGE);
    ts = query(s++);
    CHECK(ts != NULL && ts->active_version == 2 && ts->active_crc32 == crc32_compute(img2, 2970));
    /* an axis does: the built-in table (version 0) of the new shape */
    param_set(MFLC_PARAM_D1_X_MIN, -2 * 65536, s++);
    ts = query(s++);
    CHECK(ts != NULL && ts->active_version == 0);
}

/* A design switch refused by the new design's last check (D1's controller refuses d1_renew_ticks with no upper
 * bound, which D2 lean never reads) leaves the running design's tables as they were: the configuration is
 * checked whole before a table is rebuilt (found by the fuzzer: D1's table 0 was built over D2 lean's learned one
 * before D1 refused, and the rollback then put back D2 lean's built-in table, version 0). */
static void test_refused_design_switch_keeps_tables(void)
{
    fresh();
    param_set(MFLC_PARAM_DESIGN, MFLC_DESIGN_D2_LEAN, 3);
    replies();
    CHECK(reply(MFLC_MSG_PARAM_VALUE) != NULL && A.n_tables == 2);
    uint32_t size = 2u * A.n_states[0] * A.n_actions[0];
    static uint8_t img[4096];
    CHECK(size <= sizeof img);
    for (uint32_t i = 0; i < size; i++) img[i] = (uint8_t)(i * 5u + 3u);
    mflc_msg_t b = msg(MFLC_MSG_TABLE_BEGIN);
    b.u.table_begin.version = 4;
    b.u.table_begin.n_states = A.n_states[0];
    b.u.table_begin.n_actions = (uint16_t)A.n_actions[0];
    b.u.table_begin.frac_bits = (uint8_t)app_param(&A, MFLC_PARAM_FRAC_BITS);
    b.u.table_begin.disc_hash = A.disc_hash[0];
    b.u.table_begin.size = size;
    b.u.table_begin.crc32 = crc32_compute(img, size);
    b.u.table_begin.seq = 4;
    feed_msg(&b);
    for (uint32_t off = 0; off < size; off += 64u) {
        mflc_msg_t c = msg(MFLC_MSG_TABLE_CHUNK);
        c.u.table_chunk.offset = off;
        c.u.table_chunk.seq = 4;
        c.u.table_chunk.data_len = (uint16_t)(size - off < 64u ? size - off : 64u);
        memcpy(c.u.table_chunk.data, img + off, c.u.table_chunk.data_len);
        feed_msg(&c);
    }
    mflc_msg_t k = msg(MFLC_MSG_TABLE_COMMIT);
    k.u.table_commit.seq = 5;
    feed_msg(&k);
    cart(0, 0, 31000, 0, 5); /* the table becomes active at a tick boundary */
    replies();
    const mflc_table_status_t *ts = query(6);
    CHECK(ts != NULL && ts->active_version == 4 && ts->active_crc32 == crc32_compute(img, size));
    param_set(MFLC_PARAM_D1_RENEW_TICKS, 5, 7); /* lo 5, hi 0: accepted while D2 lean runs */
    replies();
    CHECK(reply(MFLC_MSG_PARAM_VALUE) != NULL);
    param_set(MFLC_PARAM_DESIGN, MFLC_DESIGN_D1_SWINGUP, 8);
    replies();
    CHECK(reply(MFLC_MSG_ACK) != NULL && reply(MFLC_MSG_ACK)->u.ack.seq == 8 &&
          reply(MFLC_MSG_ACK)->u.ack.code == MFLC_ERROR_RANGE);
    CHECK_EQ(app_param(&A, MFLC_PARAM_DESIGN), MFLC_DESIGN_D2_LEAN);
    ts = query(9);
    CHECK(ts != NULL && ts->active_version == 4 && ts->active_crc32 == crc32_compute(img, size));
    /* with the renewal bound back, the switch goes through and builds D1's table */
    param_set(MFLC_PARAM_D1_RENEW_TICKS, 5 | 40 << 16, 10);
    param_set(MFLC_PARAM_DESIGN, MFLC_DESIGN_D1_SWINGUP, 11);
    replies();
    CHECK_EQ(app_param(&A, MFLC_PARAM_DESIGN), MFLC_DESIGN_D1_SWINGUP);
    ts = query(12);
    CHECK(ts != NULL && ts->active_version == 0 && A.n_states[0] == 165u && A.n_actions[0] == 9u);
}

static void test_bad_frames_reported(void)
{
    fresh();
    uint8_t garbage[] = {0x05, 0x11, 0x22, 0x33, 0x44, 0x00};
    for (int i = 0; i < 6; i++) app_feed(&A, garbage, sizeof garbage);
    replies();
    CHECK_EQ(count(MFLC_MSG_ERROR), 4); /* at most 4 notices until a good frame */
    CHECK(got[0].u.error.msg_id == 0 && got[0].u.error.code != 0);
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 0, 3);
    app_feed(&A, garbage, sizeof garbage);
    replies();
    CHECK_EQ(count(MFLC_MSG_ERROR), 1);
}

static void test_clock_bound_in_lockstep(void)
{
    fresh();
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 40, 3);
    mode(MFLC_MODE_LOCKSTEP, MFLC_POLICY_GREEDY, 1, 4);
    cart(1, 0, 31000, 0, 4);
    replies();
    /* the host falls silent: no tick runs, the firmware clock counts 10 ms periods */
    for (int k = 0; k < 39; k++) app_timer_tick(&A);
    CHECK_EQ(replies(), 0);
    CHECK(!failsafe_active(&A.fs));
    app_timer_tick(&A); /* the 40th period: 0.4 s of silence */
    CHECK(failsafe_active(&A.fs));
    replies();
    const mflc_msg_t *t = reply(MFLC_MSG_TEXT);
    const mflc_msg_t *hb = reply(MFLC_MSG_HEARTBEAT);
    CHECK(t != NULL && t->u.text.code == APP_EVT_FAILSAFE_ENTERED);
    CHECK(hb != NULL && (hb->u.heartbeat.flags & 1u) && hb->u.heartbeat.mode == MFLC_MODE_SAFE && hb->u.heartbeat.seq == 0);
    /* the host comes back: the sensor frame releases it before its tick runs */
    cart(2, 0, 31000, 0, 4);
    replies();
    const mflc_msg_t *act = reply(MFLC_MSG_ACT_CART);
    CHECK(act != NULL && !(act->u.act_cart.flags & MFLC_ACT_CART_FLAGS_FAILSAFE));
    CHECK(reply(MFLC_MSG_TEXT) != NULL && reply(MFLC_MSG_TEXT)->u.text.code == APP_EVT_FAILSAFE_RELEASED);
    CHECK(!failsafe_active(&A.fs));
    /* IDLE: the clock does not count (the output is safe anyway) */
    mode(MFLC_MODE_IDLE, MFLC_POLICY_GREEDY, 0, 5);
    for (int k = 0; k < 100; k++) app_timer_tick(&A);
    CHECK(!failsafe_active(&A.fs));
}

/* The same application over CAN frames: handshake, a v1 peer, lockstep ticks answered once and repeated from the
 * kept payload, a bad frame reported as on serial, telemetry's rx_errors. */
static void test_can_link(void)
{
    use_can = true;
    app_init(&A);
    app_use_can(&A, 1);
    fake_clear();
    fake_can_clear();
    hello(0x77u);
    CHECK_EQ(replies(), 1);
    CHECK(reply(MFLC_MSG_HELLO_ACK) != NULL && reply(MFLC_MSG_HELLO_ACK)->u.hello_ack.nonce == 0x77u && A.paired);
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 100000, 1);
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 0, 2);
    mode(MFLC_MODE_LOCKSTEP, MFLC_POLICY_ROULETTE, 7, 3);
    CHECK_EQ(replies(), 3);
    for (uint16_t t = 1; t <= 4; t++) {
        cart(t, 0, 31000, 1000, 3);
        CHECK_EQ(replies(), 1);
        CHECK(reply(MFLC_MSG_ACT_CART) != NULL && reply(MFLC_MSG_ACT_CART)->u.act_cart.tick == t);
    }
    uint32_t ticks = A.tick;
    mflc_msg_t first = *reply(MFLC_MSG_ACT_CART);
    cart(4, 0, 31000, 1000, 3); /* the same sensor frame again: answered from the kept payload, no tick */
    CHECK_EQ(replies(), 1);
    CHECK_EQ(A.tick, ticks);
    CHECK(same(reply(MFLC_MSG_ACT_CART), &first));
    /* an unknown identifier: dropped, counted, reported with ERROR(0); the next message decodes */
    mflc_can_frame_t bad = {.id = (7u << 8) | (31u << 3) | 1u, .len = 1, .data = {0xC0}};
    app_feed_can(&A, &bad);
    CHECK_EQ(replies(), 1);
    CHECK(reply(MFLC_MSG_ERROR) != NULL && reply(MFLC_MSG_ERROR)->u.error.msg_id == 0 &&
          reply(MFLC_MSG_ERROR)->u.error.code == MFLC_ERROR_UNKNOWN_MSG);
    CHECK_EQ(A.can.rx.unknown_id, 1);
    cart(5, 0, 31000, 1000, 3);
    CHECK_EQ(replies(), 1);
    CHECK_EQ(A.tick, ticks + 1);
    /* TELEMETRY carries the bus's health as the port reports it, the counts saturated to 16 bits */
    fake_can_status = (port_can_status_t){.state = PORT_CAN_STATE_PASSIVE, .tec = 130, .rec = 7, .bus_offs = 70000u,
                                          .lost = 3};
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 1, 4);
    CHECK_EQ(replies(), 1);
    cart(6, 0, 31000, 1000, 4);
    CHECK_EQ(replies(), 2);
    const mflc_msg_t *tm = reply(MFLC_MSG_TELEMETRY);
    CHECK(tm != NULL && tm->u.telemetry.can_state == MFLC_CAN_STATE_PASSIVE && tm->u.telemetry.can_tec == 130 &&
          tm->u.telemetry.can_rec == 7 && tm->u.telemetry.can_bus_offs == 0xFFFFu && tm->u.telemetry.can_lost == 3);
    fake_can_status = (port_can_status_t){0};
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 0, 5);
    CHECK_EQ(replies(), 1);
    /* free-running (real time) over CAN as on serial: what a tick sends before its actuator frame waits and
     * follows it, in its order */
    A.deferring = true;
    A.later_len = 0;
    app_send_text(&A, MFLC_SEVERITY_INFO, APP_EVT_GUARD, "first");
    app_send_text(&A, MFLC_SEVERITY_INFO, APP_EVT_OVERRUN, "second");
    CHECK_EQ(replies(), 0);
    app_send_act_cart(&A, 9, 0, 0, 0);
    CHECK(!A.deferring);
    CHECK_EQ(replies(), 3);
    CHECK(got[0].id == MFLC_MSG_ACT_CART && got[0].u.act_cart.tick == 9);
    CHECK(got[1].id == MFLC_MSG_TEXT && got[1].u.text.code == APP_EVT_GUARD);
    CHECK(got[2].id == MFLC_MSG_TEXT && got[2].u.text.code == APP_EVT_OVERRUN);
    /* more than `later` holds: the deferred ones go first, then the rest, all in order and none lost */
    A.deferring = true;
    A.later_len = 0;
    for (uint16_t k = 0; k < 12; k++) {
        app_send_text(&A, MFLC_SEVERITY_INFO, (uint16_t)(100u + k), "a longer text that fills the buffer");
    }
    app_send_act_cart(&A, 10, 0, 0, 0);
    CHECK_EQ(replies(), 13);
    uint16_t next = 100;
    for (size_t i = 0; i < n_got; i++) {
        if (got[i].id == MFLC_MSG_TEXT) {
            CHECK_EQ(got[i].u.text.code, next);
            next++;
        }
    }
    CHECK_EQ(next, 112);
    CHECK(got[12].id != MFLC_MSG_ACT_CART); /* the last texts were deferred behind the actuator frame */
    /* a peer of protocol v1 over CAN (no v1 framing on CAN: its HELLO is the same transfer): ERROR(VERSION), then
     * a HELLO_ACK naming this version, and the session ends as after any mismatching HELLO */
    mflc_msg_t h = msg(MFLC_MSG_HELLO);
    h.u.hello.protocol_version = 1;
    h.u.hello.nonce = 5;
    feed_msg(&h);
    CHECK_EQ(replies(), 2);
    CHECK(got[0].id == MFLC_MSG_ERROR && got[0].u.error.code == MFLC_ERROR_VERSION);
    CHECK(got[1].id == MFLC_MSG_HELLO_ACK && got[1].u.hello_ack.protocol_version == MFLC_PROTOCOL_VERSION);
    CHECK(!A.paired);
    use_can = false;
}

/* The port's reset report goes out as TEXT(RESET) after every matching HELLO (a host that connects later still
 * learns why the board restarted), never to a mismatched one; TELEMETRY carries the link's receive errors
 * (saturated to 16 bits) and the reset cause. */
static void test_reset_report_and_link_errors(void)
{
    static const char report[] = "watchdog (IWDG) #3";
    fake_boot_text = report;
    fake_reset_cause = PORT_RESET_WATCHDOG;
    fake_link_overruns = 70000u;
    fake_link_framing = 5u;
    app_init(&A);
    fake_clear();
    hello(0x55u);
    replies();
    CHECK_EQ(n_got, 2);
    CHECK_EQ(got[0].id, MFLC_MSG_HELLO_ACK);
    CHECK_EQ(got[1].id, MFLC_MSG_TEXT);
    CHECK_EQ(got[1].u.text.code, MFLC_EVENT_RESET);
    CHECK_EQ(got[1].u.text.severity, MFLC_SEVERITY_CRITICAL);
    CHECK_EQ(got[1].u.text.text_len, sizeof report - 1u);
    CHECK(memcmp(got[1].u.text.text, report, sizeof report - 1u) == 0);
    /* the same session's HELLO again: reported again */
    hello(0x55u);
    replies();
    CHECK_EQ(count(MFLC_MSG_TEXT), 1);
    /* a HELLO of another schema: refused, no report */
    mflc_msg_t h = msg(MFLC_MSG_HELLO);
    h.u.hello.protocol_version = MFLC_PROTOCOL_VERSION;
    h.u.hello.schema_hash = MFLC_SCHEMA_HASH ^ 1u;
    h.u.hello.nonce = 0x66u;
    feed_msg(&h);
    replies();
    CHECK(reply(MFLC_MSG_HELLO_ACK) != NULL);
    CHECK_EQ(count(MFLC_MSG_TEXT), 0);

    hello(0x77u);
    param_set(MFLC_PARAM_FAILSAFE_TICKS, 100000, 1);
    param_set(MFLC_PARAM_TELEMETRY_TICKS, 1, 2);
    mode(MFLC_MODE_LOCKSTEP, MFLC_POLICY_GREEDY, 1, 3);
    replies();
    cart(1, 0, 31000, 1000, 3);
    replies();
    const mflc_msg_t *t = reply(MFLC_MSG_TELEMETRY);
    CHECK(t != NULL);
    if (t != NULL) {
        CHECK_EQ(t->u.telemetry.link_overruns, 0xFFFFu);
        CHECK_EQ(t->u.telemetry.link_framing, 5u);
        CHECK_EQ(t->u.telemetry.reset_cause, MFLC_RESET_CAUSE_WATCHDOG);
    }
    fake_boot_text = NULL;
    fake_reset_cause = PORT_RESET_POWER_ON;
    fake_link_overruns = fake_link_framing = 0u;
}

int main(void)
{
    RUN_TEST(test_handshake_and_v1_peer);
    RUN_TEST(test_requests_in_order_once);
    RUN_TEST(test_idempotent_ticks);
    RUN_TEST(test_experience_ring);
    RUN_TEST(test_tables_and_updates);
    RUN_TEST(test_refused_design_switch_keeps_tables);
    RUN_TEST(test_bad_frames_reported);
    RUN_TEST(test_clock_bound_in_lockstep);
    RUN_TEST(test_can_link);
    RUN_TEST(test_reset_report_and_link_errors);
    return CHECK_DONE();
}
