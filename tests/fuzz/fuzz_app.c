/* fuzz_app.c - fuzz harness of the application layer: the frame feed, the handshake, parameters, modes, the
 * table transfer state machine, lockstep ticks and the experience ring, on a fake port (tests/c/app).
 *
 * Built two ways from this one file (as fuzz_proto.c):
 *   clang -fsanitize=fuzzer,address,undefined ...           -> libFuzzer target (corpus in tests/fuzz/corpus_app)
 *   cc -DMFLC_FUZZ_STANDALONE -fsanitize=address,undefined  -> stand-alone: replays files, or N seeded inputs
 *
 * The input is a program of operations, so that the fuzzer reaches past the CRC: most operations build a
 * valid frame of a message whose payload bytes come from the input (its sequence id made the expected one
 * when a flag bit says so, else left as the input gives it), others feed raw bytes, a v1-framed HELLO, or a
 * 10 ms period of the firmware clock. The session is opened first unless the input's first byte says not.
 * Properties checked after every operation: no memory error (sanitizers); every byte the firmware wrote is a
 * frame that decodes; every table that no Q update touched since it became active holds exactly the image
 * whose CRC its transfer declared (a corrupt or half-received table is never active); versions never go back
 * while the shape stays; the kept actuator frame fits its buffer.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "app_internal.h"
#include "crc32.h"
#include "fake_port.h"

static app_t A;

static void fail(const char *what)
{
    fprintf(stderr, "fuzz property violated: %s\n", what);
    abort();
}

/* Input reader: bytes run out as zeros. */
typedef struct {
    const uint8_t *p;
    size_t n, i;
} rd_t;

static uint8_t rd8(rd_t *r)
{
    return r->i < r->n ? r->p[r->i++] : 0u;
}

static void feed_frame(const mflc_msg_t *m, bool v1)
{
    static uint8_t f[MFLC_FRAME_MAX_ENCODED];
    int n = v1 ? mflc_frame_encode_v1(m, f, sizeof f) : mflc_frame_encode(m, f, sizeof f);
    if (n > 0) {
        app_feed(&A, f, (size_t)n);
    }
}

static void hello(uint32_t nonce, bool v1)
{
    mflc_msg_t m;
    memset(&m, 0, sizeof m);
    m.id = MFLC_MSG_HELLO;
    m.u.hello.protocol_version = v1 ? 1u : MFLC_PROTOCOL_VERSION;
    m.u.hello.schema_hash = v1 ? 0x2F937DF4u : MFLC_SCHEMA_HASH;
    m.u.hello.nonce = nonce;
    feed_frame(&m, v1);
}

/* Sets the seq field of m (wherever the message has it). */
static void set_seq(mflc_msg_t *m, uint16_t seq)
{
    if (mflc_msg_seq(m) < 0) {
        return;
    }
    switch (m->id) {
    case MFLC_MSG_HEARTBEAT: m->u.heartbeat.seq = seq; break;
    case MFLC_MSG_HIL_CART: m->u.hil_cart.seq = seq; break;
    case MFLC_MSG_HIL_DRONE: m->u.hil_drone.seq = seq; break;
    case MFLC_MSG_HIL_ROBOT: m->u.hil_robot.seq = seq; break;
    case MFLC_MSG_TABLE_BEGIN: m->u.table_begin.seq = seq; break;
    case MFLC_MSG_TABLE_CHUNK: m->u.table_chunk.seq = seq; break;
    case MFLC_MSG_TABLE_COMMIT: m->u.table_commit.seq = seq; break;
    case MFLC_MSG_TABLE_QUERY: m->u.table_query.seq = seq; break;
    case MFLC_MSG_TABLE_READ: m->u.table_read.seq = seq; break;
    case MFLC_MSG_Q_UPDATE: m->u.q_update.seq = seq; break;
    case MFLC_MSG_PARAM_GET: m->u.param_get.seq = seq; break;
    case MFLC_MSG_PARAM_SET: m->u.param_set.seq = seq; break;
    case MFLC_MSG_MODE: m->u.mode.seq = seq; break;
    case MFLC_MSG_EPISODE: m->u.episode.seq = seq; break;
    case MFLC_MSG_EXP_REQUEST: m->u.exp_request.seq = seq; break;
    default: break;
    }
}

static void transfer(rd_t *r, uint8_t op)
{
    uint8_t t = (uint8_t)(rd8(r) % APP_MAX_TABLES);
    if (t >= A.n_tables) {
        return;
    }
    const qtable_store_t *st = &A.store[t];
    if (st->cfg.kind != QTABLE_KIND_DENSE) {
        return;
    }
    static uint8_t img[APP_SLOT_BYTES];
    uint32_t size = 2u * st->cfg.n_states * st->cfg.n_actions;
    for (uint32_t i = 0; i < size; i++) img[i] = (uint8_t)(i * 7u + rd8(r));
    qtable_identity_t id;
    qtable_identity(st, &id);
    static mflc_msg_t m;
    memset(&m, 0, sizeof m);
    m.id = MFLC_MSG_TABLE_BEGIN;
    mflc_table_begin_t *b = &m.u.table_begin;
    b->table_id = t;
    b->version = id.version + 1u + (rd8(r) & 1u);
    b->n_states = st->cfg.n_states;
    b->n_actions = st->cfg.n_actions;
    b->frac_bits = st->cfg.frac_bits;
    b->disc_hash = st->cfg.disc_hash;
    b->size = size;
    b->crc32 = crc32_compute(img, size);
    uint16_t bseq = (uint16_t)(A.link.rx_seq + 1u);
    b->seq = bseq;
    feed_frame(&m, false);
    uint32_t g = MFLC_TABLE_GRANULE;
    for (uint32_t off = 0; off < size;) {
        uint32_t len = g * (1u + rd8(r) % (MFLC_TABLE_CHUNK_SIZE / g));
        if (len > size - off) len = size - off;
        uint8_t how = rd8(r);
        if ((how & 0x0Fu) != 0u || !(op & 0x80u)) { /* else left out */
            memset(&m, 0, sizeof m);
            m.id = MFLC_MSG_TABLE_CHUNK;
            m.u.table_chunk.table_id = t;
            m.u.table_chunk.offset = off;
            m.u.table_chunk.seq = bseq;
            m.u.table_chunk.data_len = (uint16_t)len;
            memcpy(m.u.table_chunk.data, img + off, len);
            if ((how & 0xF0u) == 0xF0u) m.u.table_chunk.data[len / 2u] ^= 0x20u; /* corrupted in the host */
            feed_frame(&m, false);
        }
        off += len;
    }
    memset(&m, 0, sizeof m);
    m.id = MFLC_MSG_TABLE_COMMIT;
    m.u.table_commit.table_id = t;
    m.u.table_commit.seq = (uint16_t)(A.link.rx_seq + 1u);
    feed_frame(&m, false);
}

static uint32_t last_version[APP_MAX_TABLES];
static uint32_t last_shape[APP_MAX_TABLES];

static void check(void)
{
    /* everything written decodes */
    static mflc_deframer_t d;
    static mflc_msg_t m;
    mflc_deframer_init(&d);
    for (size_t i = 0; i < fake_out_len; i++) {
        if (mflc_deframer_push(&d, fake_out[i], &m) < 0) fail("the firmware wrote a frame that does not decode");
    }
    fake_clear();
    if (A.link.act_len > sizeof A.link.act_frame) fail("kept actuator frame overflow");
    for (unsigned t = 0; t < A.n_tables; t++) {
        const qtable_store_t *st = &A.store[t];
        qtable_identity_t id;
        qtable_identity(st, &id);
        /* a new shape, discretisation or Q format (frac_bits) rebuilds the table: version 0 is right then */
        uint32_t shape = A.n_states[t] * 131u + A.n_actions[t] * 7u + A.disc_hash[t] + st->cfg.kind * 31u +
                         st->cfg.frac_bits * 1021u;
        if (shape == last_shape[t] && id.version < last_version[t]) fail("active table version went back");
        last_shape[t] = shape;
        last_version[t] = id.version;
        if (id.version > 0 && id.updates == 0 && st->update_errors == 0 && qtable_content_crc(st) != id.crc32) {
            fail("an active table is not the image its transfer declared");
        }
    }
    /* a table that left the configuration (a design with fewer tables) is a new table when it comes back */
    for (unsigned t = A.n_tables; t < APP_MAX_TABLES; t++) {
        last_shape[t] = 0;
        last_version[t] = 0;
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    rd_t r = {data, size, 0};
    app_init(&A);
    fake_clear();
    memset(last_version, 0, sizeof last_version);
    memset(last_shape, 0, sizeof last_shape);
    uint8_t flags = rd8(&r);
    if (!(flags & 0x80u)) {
        hello(0x600DF00Du, false);
    }
    if (flags & 0x40u) {
        /* telemetry every 3 ticks, so its path is reached in a short input */
        static mflc_msg_t m;
        memset(&m, 0, sizeof m);
        m.id = MFLC_MSG_PARAM_SET;
        m.u.param_set.param_id = MFLC_PARAM_TELEMETRY_TICKS;
        m.u.param_set.value = 3;
        m.u.param_set.seq = (uint16_t)(A.link.rx_seq + 1u);
        feed_frame(&m, false);
    }
    check();
    for (int ops = 0; r.i < r.n && ops < 400; ops++) {
        uint8_t op = rd8(&r);
        switch (op % 8u) {
        case 0: { /* raw bytes (noise, partial frames, delimiters) */
            uint8_t len = (uint8_t)(rd8(&r) % 48u);
            static uint8_t raw[48];
            for (uint8_t i = 0; i < len; i++) raw[i] = rd8(&r);
            app_feed(&A, raw, len);
            break;
        }
        case 5: /* a whole table transfer of the right shape: image from the input, chunks of random sizes in
                 * a random order, some left out or corrupted (the declared CRC then does not match), commit */
            transfer(&r, op);
            break;
        case 6:
            app_timer_tick(&A);
            break;
        case 7:
            hello((uint32_t)rd8(&r) << 8 | rd8(&r), (op & 0x10u) != 0u);
            break;
        default: { /* a valid frame of a message built from the input */
            uint8_t id = (uint8_t)(1u + rd8(&r) % (MFLC_MSG_COUNT + 1u));
            const mflc_msg_info_t *info = mflc_msg_info(id);
            if (info == NULL) break;
            size_t len = info->min_len;
            if (info->var_elem) {
                size_t k = rd8(&r);
                if (op & 0x40u) k = k * 4u + rd8(&r) % 4u; /* up to whole table chunks */
                size_t kmax = (info->max_len - info->min_len) / info->var_elem;
                len += (k % (kmax + 1u)) * info->var_elem;
            }
            static uint8_t pl[MFLC_MAX_PAYLOAD];
            for (size_t i = 0; i < len; i++) pl[i] = rd8(&r);
            static mflc_msg_t m;
            if (mflc_decode_payload(id, pl, len, &m) != 0) fail("valid length refused");
            if (op & 0x08u) {
                /* in sequence: a request takes the next id, a sensor frame the last, a chunk its transfer's */
                uint16_t s = (uint16_t)(A.link.rx_seq + 1u);
                if (id == MFLC_MSG_HIL_CART || id == MFLC_MSG_HIL_DRONE || id == MFLC_MSG_HIL_ROBOT) s = A.link.rx_seq;
                if (id == MFLC_MSG_TABLE_CHUNK) {
                    uint8_t t = (uint8_t)(m.u.table_chunk.table_id % APP_MAX_TABLES);
                    m.u.table_chunk.table_id = t;
                    s = A.link.begin_seq[t];
                    m.u.table_chunk.offset %= 4096u;
                    m.u.table_chunk.offset &= ~31u;
                }
                if (id == MFLC_MSG_PARAM_SET && (op & 0x20u)) {
                    /* a value in range of an existing parameter, so configure() runs */
                    const mflc_param_info_t *p = &mflc_params[m.u.param_set.param_id % MFLC_PARAM_COUNT];
                    m.u.param_set.param_id = p->id;
                    int64_t span = (int64_t)p->max - p->min + 1;
                    m.u.param_set.value = (int32_t)(p->min + (int64_t)((uint32_t)m.u.param_set.value % (uint64_t)span));
                }
                set_seq(&m, s);
            }
            feed_frame(&m, false);
            break;
        }
        }
        check();
    }
    return 0;
}

#ifdef MFLC_FUZZ_STANDALONE
static uint32_t xs(uint32_t *s)
{
    *s ^= *s << 13;
    *s ^= *s >> 17;
    *s ^= *s << 5;
    return *s;
}

int main(int argc, char **argv)
{
    long iters = 0;
    uint32_t seed = 1;
    int files = 0;
    static uint8_t buf[1 << 16];
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "-n") == 0 && i + 1 < argc) { iters = atol(argv[++i]); continue; }
        if (strcmp(argv[i], "-s") == 0 && i + 1 < argc) { seed = (uint32_t)strtoul(argv[++i], NULL, 0); continue; }
        FILE *f = fopen(argv[i], "rb");
        if (!f) { fprintf(stderr, "cannot open %s\n", argv[i]); return 2; }
        size_t n = fread(buf, 1, sizeof buf, f);
        fclose(f);
        LLVMFuzzerTestOneInput(buf, n);
        files++;
    }
    for (long it = 0; it < iters; it++) {
        size_t n = 1u + xs(&seed) % 2000u;
        for (size_t i = 0; i < n; i++) {
            uint32_t v = xs(&seed);
            /* biased towards in-sequence frames of requests and sensor frames */
            buf[i] = (uint8_t)(i % 3u == 1u && (v & 0x300u) ? ((v & 0xF7u) | 0x08u) : v);
        }
        buf[0] &= 0x7Fu;
        LLVMFuzzerTestOneInput(buf, n);
    }
    printf("fuzz_app standalone: %d files, %ld random inputs, 0 crashes\n", files, iters);
    return 0;
}
#endif
