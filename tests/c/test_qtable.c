/* test_qtable.c - table store: verification refuses bad tables, chunking, swap at tick boundary, updates, sparse form. */
#include <string.h>

#include "check.h"
#include "crc32.h"
#include "qtable.h"

/* D1 knowledge: 165 states (x 11 * omega 15) x 9 actions (dx), Q3.12. */
enum { NS = 165, NA = 9, IMG = NS * NA * 2 };
#define HASH 0x188a98f0u
static _Alignas(4) int16_t slot_a[NS * NA], slot_b[NS * NA];
static uint8_t img[IMG];

static qtable_config_t dense_cfg(void)
{
    qtable_config_t c = {7, QTABLE_KIND_DENSE, 12, NS, NA, 0, HASH, {slot_a, slot_b}, sizeof slot_a};
    return c;
}

/* Fill the image with entry (s, a) = f(s, a, seed), little-endian, and describe it. */
static qtable_desc_t make_dense(uint32_t version, int seed)
{
    for (uint32_t i = 0; i < NS * NA; i++) {
        uint16_t v = (uint16_t)(int16_t)((int)(i * 37u) - 20000 + seed);
        img[2 * i] = (uint8_t)(v & 0xFFu);
        img[2 * i + 1] = (uint8_t)(v >> 8);
    }
    qtable_desc_t d = {7, QTABLE_KIND_DENSE, 12, NS, NA, 0, 0, HASH, version, crc32_compute(img, IMG)};
    return d;
}

static int16_t img_entry(uint32_t s, uint32_t a)
{
    uint32_t i = s * NA + a;
    return (int16_t)(uint16_t)(img[2 * i] | (img[2 * i + 1] << 8));
}

/* Send every chunk (in reverse order, to show order does not matter). */
static int send_all(qtable_store_t *st, const uint8_t *image, uint32_t bytes)
{
    uint32_t n = (bytes + QTABLE_CHUNK_BYTES - 1) / QTABLE_CHUNK_BYTES;
    for (uint32_t c = n; c-- > 0;) {
        uint32_t off = c * QTABLE_CHUNK_BYTES;
        uint32_t len = bytes - off < QTABLE_CHUNK_BYTES ? bytes - off : QTABLE_CHUNK_BYTES;
        int rc = qtable_write_chunk(st, off, image + off, len);
        if (rc != MFLC_OK) return rc;
    }
    return MFLC_OK;
}

static bool active_matches_image(const qtable_store_t *st)
{
    for (uint32_t s = 0; s < NS; s++) {
        const int16_t *row = qtable_row(st, s);
        for (uint32_t a = 0; a < NA; a++) {
            if (row[a] != img_entry(s, a)) return false;
        }
    }
    return true;
}

static void test_init(void)
{
    qtable_store_t st;
    qtable_config_t c = dense_cfg();
    c.initial_value = 123;
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    int16_t v = 0;
    CHECK_EQ(qtable_get(&st, 164, 8, &v), MFLC_OK);
    CHECK_EQ(v, 123);
    CHECK_EQ(qtable_get(&st, 165, 0, &v), MFLC_ERR_RANGE);
    CHECK_EQ(qtable_get(&st, 0, 9, &v), MFLC_ERR_RANGE);
    CHECK(qtable_row(&st, 165) == NULL);
    qtable_identity_t id;
    qtable_identity(&st, &id);
    CHECK_EQ(id.version, 0);
    CHECK_EQ(id.table_id, 7);
    CHECK_EQ(qtable_capacity(&st), NS);
    qtable_config_t bad = dense_cfg();
    bad.slot_bytes = IMG - 1;
    CHECK_EQ(qtable_init(&st, &bad), MFLC_ERR_NOSPACE);
    bad = dense_cfg();
    bad.slot[1] = (uint8_t *)slot_b + 2; /* misaligned */
    CHECK_EQ(qtable_init(&st, &bad), MFLC_ERR_ARG);
    bad = dense_cfg();
    bad.n_actions = QTABLE_MAX_ACTIONS + 1;
    CHECK_EQ(qtable_init(&st, &bad), MFLC_ERR_ARG);
    bad = dense_cfg();
    bad.frac_bits = 16;
    CHECK_EQ(qtable_init(&st, &bad), MFLC_ERR_ARG);
}

static void test_good_table_swaps_at_boundary(void)
{
    qtable_store_t st;
    qtable_config_t c = dense_cfg();
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    qtable_desc_t d = make_dense(1, 0);
    CHECK_EQ(qtable_begin(&st, &d), MFLC_OK);
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_OK);
    CHECK_EQ(qtable_rx_state(&st), QTABLE_RX_READY);
    /* completed mid-tick: the rest of this tick still sees the old table */
    const int16_t *row = qtable_row(&st, 10);
    CHECK_EQ(row[3], 0);
    CHECK(!active_matches_image(&st));
    CHECK(qtable_tick_boundary(&st));
    CHECK(active_matches_image(&st));
    qtable_identity_t id;
    qtable_identity(&st, &id);
    CHECK_EQ(id.version, 1);
    CHECK_EQ(id.crc32, d.crc32);
    CHECK_EQ(id.updates, 0);
    CHECK(!qtable_tick_boundary(&st)); /* nothing more to swap */
    /* a second, newer table replaces it the same way, using the other slot */
    qtable_desc_t d2 = make_dense(2, 5);
    CHECK_EQ(qtable_begin(&st, &d2), MFLC_OK);
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    CHECK(!active_matches_image(&st)); /* receiving does not disturb the active table */
    CHECK_EQ(qtable_commit(&st), MFLC_OK);
    CHECK(qtable_tick_boundary(&st));
    CHECK(active_matches_image(&st));
    CHECK_EQ(st.swaps, 2);
}

/* Every bad descriptor or image is refused and never becomes active. */
static void test_bad_tables_never_active(void)
{
    qtable_store_t st;
    qtable_config_t c = dense_cfg();
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    qtable_desc_t good = make_dense(3, 1);
    qtable_desc_t d;
    d = good; d.n_states = NS + 1;      CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_DIMS);
    d = good; d.n_actions = NA - 1;     CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_DIMS);
    d = good; d.kind = QTABLE_KIND_SPARSE; CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_DIMS);
    d = good; d.n_records = 4;          CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_DIMS);
    d = good; d.frac_bits = 10;         CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_QFORMAT);
    d = good; d.disc_hash ^= 1u;        CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_HASH);
    d = good; d.version = 0;            CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_VERSION);
    d = good; d.table_id = 8;           CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_ARG);
    CHECK_EQ(qtable_rx_state(&st), QTABLE_RX_IDLE);
    CHECK_EQ(qtable_write_chunk(&st, 0, img, QTABLE_CHUNK_BYTES), MFLC_ERR_STATE); /* no begin */

    /* wrong CRC: every chunk arrives, commit refuses, reception dropped, no swap */
    d = good; d.crc32 ^= 0x80000000u;
    CHECK_EQ(qtable_begin(&st, &d), MFLC_OK);
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_ERR_CRC);
    CHECK_EQ(qtable_rx_state(&st), QTABLE_RX_IDLE);
    CHECK(!qtable_tick_boundary(&st));
    CHECK(!active_matches_image(&st));
    /* a corrupted byte in transit: same */
    CHECK_EQ(qtable_begin(&st, &good), MFLC_OK);
    img[1000] ^= 0x10u;
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    img[1000] ^= 0x10u;
    CHECK_EQ(qtable_commit(&st), MFLC_ERR_CRC);
    CHECK(!qtable_tick_boundary(&st));
    int16_t v;
    CHECK_EQ(qtable_get(&st, 0, 0, &v), MFLC_OK);
    CHECK_EQ(v, 0); /* still the built-in table */

    /* version rule: after version 3 is active, 3 and 2 are refused, 4 accepted */
    CHECK_EQ(qtable_begin(&st, &good), MFLC_OK);
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_OK);
    CHECK(qtable_tick_boundary(&st));
    d = good;                       CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_VERSION);
    d = good; d.version = 2;        CHECK_EQ(qtable_begin(&st, &d), MFLC_ERR_VERSION);
    d = good; d.version = 4;        CHECK_EQ(qtable_begin(&st, &d), MFLC_OK);
}

/* Chunks of the D1 image (2970 bytes) at the protocol's chunk size. */
#define NCH ((IMG + QTABLE_CHUNK_BYTES - 1) / QTABLE_CHUNK_BYTES)
#define LAST_OFF ((NCH - 1) * QTABLE_CHUNK_BYTES)

static void test_chunk_bounds(void)
{
    qtable_store_t st;
    qtable_config_t c = dense_cfg();
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    qtable_desc_t d = make_dense(1, 0);
    CHECK_EQ(qtable_begin(&st, &d), MFLC_OK);
    static uint8_t buf[QTABLE_CHUNK_BYTES + 1];
    CHECK_EQ(qtable_write_chunk(&st, IMG, buf, 1), MFLC_ERR_RANGE);                        /* past the end */
    CHECK_EQ(qtable_write_chunk(&st, NCH * QTABLE_CHUNK_BYTES, buf, 16), MFLC_ERR_RANGE); /* one chunk past */
    CHECK_EQ(qtable_write_chunk(&st, 0xFFFFFE00u, buf, QTABLE_CHUNK_BYTES), MFLC_ERR_RANGE);
    CHECK_EQ(qtable_write_chunk(&st, 10, buf, QTABLE_CHUNK_BYTES), MFLC_ERR_RANGE);    /* misaligned */
    CHECK_EQ(qtable_write_chunk(&st, 0, buf, QTABLE_CHUNK_BYTES - 1), MFLC_ERR_RANGE); /* short */
    CHECK_EQ(qtable_write_chunk(&st, 0, buf, QTABLE_CHUNK_BYTES + 1), MFLC_ERR_RANGE); /* long */
    CHECK_EQ(qtable_write_chunk(&st, 0, buf, 0), MFLC_ERR_RANGE);                      /* empty */
    CHECK_EQ(qtable_write_chunk(&st, 0, buf, 48), MFLC_ERR_RANGE);    /* not whole granules, not the end */
    CHECK_EQ(qtable_write_chunk(&st, 16, buf, 32), MFLC_ERR_RANGE);   /* not on a granule */
    CHECK_EQ(qtable_write_chunk(&st, 32, img + 32, 64), MFLC_OK);     /* small chunks for a noisy link */
    CHECK_EQ(qtable_write_chunk(&st, IMG - 25, img + IMG - 25, 25), MFLC_ERR_RANGE); /* ends, but misaligned */
    CHECK_EQ(qtable_write_chunk(&st, IMG - 2970 % 32, img + IMG - 2970 % 32, 2970 % 32), MFLC_OK); /* the tail */
    CHECK(IMG - LAST_OFF < QTABLE_CHUNK_BYTES); /* the D1 image ends with a short chunk */
    CHECK_EQ(qtable_write_chunk(&st, LAST_OFF, buf, QTABLE_CHUNK_BYTES), MFLC_ERR_RANGE); /* last is short */
    const uint8_t *tail = img + LAST_OFF;
    int rc_last = qtable_write_chunk(&st, LAST_OFF, tail, IMG - LAST_OFF);
    CHECK_EQ(rc_last, MFLC_OK);
    CHECK_EQ(qtable_write_chunk(&st, 0, NULL, QTABLE_CHUNK_BYTES), MFLC_ERR_ARG);
    /* an image beyond QTABLE_MAX_GRANULES granules can never begin, even if a slot could hold it */
    enum { HS = (QTABLE_MAX_GRANULES * QTABLE_GRANULE_BYTES) / 128 + 1, HA = 64 }; /* 2 HS HA bytes > limit */
    static _Alignas(4) int16_t huge_a[HS * HA], huge_b[HS * HA];
    qtable_config_t ch = {1, QTABLE_KIND_DENSE, 12, HS, HA, 0, 0, {huge_a, huge_b}, sizeof huge_a};
    CHECK_EQ(qtable_init(&st, &ch), MFLC_OK);
    qtable_desc_t dh = {1, QTABLE_KIND_DENSE, 12, HS, HA, 0, 0, 0, 1, 0};
    CHECK_EQ(qtable_begin(&st, &dh), MFLC_ERR_NOSPACE);
    /* and one larger than the slot cannot either */
    ch.n_states = 10;
    ch.slot_bytes = 10 * HA * 2;
    CHECK_EQ(qtable_init(&st, &ch), MFLC_OK);
    dh.n_states = 10;
    CHECK_EQ(qtable_begin(&st, &dh), MFLC_OK);
}

/* A half-received table: commit refused, the missing bitmap names exactly the absent chunks. */
static void test_half_received(void)
{
    qtable_store_t st;
    qtable_config_t c = dense_cfg();
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    qtable_desc_t d = make_dense(1, 0);
    CHECK_EQ(qtable_begin(&st, &d), MFLC_OK);
    CHECK(NCH >= 4);
    bool sent[NCH] = {false};
    sent[0] = sent[2] = sent[NCH - 1] = true;
    for (uint32_t i = 0; i < NCH; i++) {
        if (!sent[i]) continue;
        uint32_t off = i * QTABLE_CHUNK_BYTES;
        uint32_t len = IMG - off < QTABLE_CHUNK_BYTES ? IMG - off : QTABLE_CHUNK_BYTES;
        CHECK_EQ(qtable_write_chunk(&st, off, img + off, len), MFLC_OK);
    }
    CHECK_EQ(qtable_write_chunk(&st, 0, img, QTABLE_CHUNK_BYTES), MFLC_OK); /* repeats are fine */
    enum { NG = (IMG + QTABLE_GRANULE_BYTES - 1) / QTABLE_GRANULE_BYTES, GPC = QTABLE_CHUNK_BYTES / QTABLE_GRANULE_BYTES };
    CHECK_EQ(NG, 93); /* 2970 bytes: 92 granules and a 26-byte tail */
    uint8_t bm[(NG + 7) / 8 + 1];
    memset(bm, 0xAA, sizeof bm);
    uint32_t n_granules = 0, n_missing = 0;
    CHECK_EQ(qtable_missing(&st, bm, (NG + 7) / 8 - 1, &n_granules, &n_missing), MFLC_ERR_NOSPACE);
    CHECK_EQ(qtable_missing(&st, bm, sizeof bm, &n_granules, &n_missing), MFLC_OK);
    CHECK_EQ(n_granules, NG);
    unsigned wrong = 0, want_missing = 0;
    for (uint32_t g = 0; g < NG; g++) {
        bool missing = (bm[g / 8] >> (g % 8)) & 1u;
        wrong += missing == sent[g / GPC];
        want_missing += !sent[g / GPC];
    }
    CHECK_EQ(wrong, 0);
    CHECK_EQ(n_missing, want_missing);
    CHECK_EQ(bm[0], 0);                      /* chunk 0 = granules 0..15 received, LSB first */
    CHECK_EQ(bm[2], 0xFF);                   /* chunk 1 = granules 16..31 missing */
    CHECK_EQ(bm[sizeof bm - 1], 0xAA); /* untouched beyond ceil(n_granules / 8) bytes */
    CHECK_EQ(qtable_commit(&st), MFLC_ERR_STATE);
    CHECK_EQ(qtable_rx_state(&st), QTABLE_RX_RECEIVING); /* the host may fill the gaps */
    CHECK(!qtable_tick_boundary(&st));
    CHECK(!active_matches_image(&st));
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    CHECK_EQ(qtable_missing(&st, bm, sizeof bm, NULL, &n_missing), MFLC_OK);
    CHECK_EQ(n_missing, 0);
    CHECK_EQ(qtable_commit(&st), MFLC_OK);
    CHECK(qtable_tick_boundary(&st));
    CHECK(active_matches_image(&st));
    CHECK_EQ(qtable_missing(&st, bm, sizeof bm, NULL, NULL), MFLC_ERR_STATE); /* idle */

    /* a new begin restarts reception and drops a staged-but-not-swapped table */
    qtable_desc_t d2 = make_dense(2, 9);
    CHECK_EQ(qtable_begin(&st, &d2), MFLC_OK);
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_OK);
    qtable_desc_t d3 = make_dense(3, 11);
    CHECK_EQ(qtable_begin(&st, &d3), MFLC_OK);
    CHECK(!qtable_tick_boundary(&st));
    qtable_identity_t id;
    qtable_identity(&st, &id);
    CHECK_EQ(id.version, 1);
    qtable_abort(&st);
    CHECK_EQ(qtable_rx_state(&st), QTABLE_RX_IDLE);
}

static void test_single_entry_updates(void)
{
    qtable_store_t st;
    qtable_config_t c = dense_cfg();
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    int16_t v = 0;
    CHECK_EQ(qtable_set_entry(&st, 82, 4, 4096), MFLC_OK);
    CHECK_EQ(qtable_get(&st, 82, 4, &v), MFLC_OK);
    CHECK_EQ(v, 4096);
    CHECK_EQ(qtable_set_entry(&st, NS, 0, 1), MFLC_ERR_RANGE);
    CHECK_EQ(qtable_set_entry(&st, 0, NA, 1), MFLC_ERR_RANGE);
    /* queued updates are invisible until the tick boundary */
    CHECK_EQ(qtable_queue_update(&st, 1, 1, -7), MFLC_OK);
    CHECK_EQ(qtable_queue_update(&st, 1, 1, -8), MFLC_OK); /* applied in order: last wins */
    CHECK_EQ(qtable_get(&st, 1, 1, &v), MFLC_OK);
    CHECK_EQ(v, 0);
    CHECK(!qtable_tick_boundary(&st));
    CHECK_EQ(qtable_get(&st, 1, 1, &v), MFLC_OK);
    CHECK_EQ(v, -8);
    qtable_identity_t id;
    qtable_identity(&st, &id);
    CHECK_EQ(id.updates, 3);
    /* queue capacity */
    for (uint32_t i = 0; i < QTABLE_QUEUE_LEN; i++) CHECK_EQ(qtable_queue_update(&st, i, 0, (int16_t)i), MFLC_OK);
    CHECK_EQ(qtable_queue_update(&st, 0, 0, 1), MFLC_ERR_NOSPACE);
    CHECK_EQ(qtable_queue_update(&st, NS, 0, 1), MFLC_ERR_RANGE);
    CHECK(!qtable_tick_boundary(&st));
    CHECK_EQ(qtable_get(&st, 15, 0, &v), MFLC_OK);
    CHECK_EQ(v, 15);
    CHECK_EQ(qtable_queue_update(&st, 0, 0, 1), MFLC_OK); /* room again */
    /* an update still queued when a transfer begins goes to the old table: the new image supersedes it */
    qtable_desc_t d = make_dense(1, 0);
    CHECK_EQ(qtable_begin(&st, &d), MFLC_OK);
    CHECK_EQ(qtable_get(&st, 0, 0, &v), MFLC_OK);
    CHECK_EQ(v, 1); /* applied at the begin */
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_OK);
    CHECK(qtable_tick_boundary(&st));
    CHECK(active_matches_image(&st));
    qtable_identity(&st, &id);
    CHECK_EQ(id.updates, 0);
}

/* Host mirror of the D1 table: the image with the same updates, for content CRCs. */
static uint32_t mirror_crc(const int16_t *mirror)
{
    static uint8_t b[IMG];
    for (uint32_t i = 0; i < NS * NA; i++) {
        b[2 * i] = (uint8_t)((uint16_t)mirror[i] & 0xFFu);
        b[2 * i + 1] = (uint8_t)((uint16_t)mirror[i] >> 8);
    }
    return crc32_compute(b, IMG);
}

/* The case: Q updates arriving while a table is being received, after its COMMIT and before the tick
 * boundary, or before its BEGIN are never lost; the content CRC always equals the host's CRC of its table. */
static void test_updates_and_transfers_in_any_order(void)
{
    qtable_store_t st;
    qtable_config_t c = dense_cfg();
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    static int16_t mirror[NS * NA];
    memset(mirror, 0, sizeof mirror);
    CHECK_EQ(qtable_content_crc(&st), mirror_crc(mirror));
    /* the host takes its image (version 1), then keeps learning while it sends it */
    qtable_desc_t d = make_dense(1, 5);
    for (uint32_t i = 0; i < NS * NA; i++) mirror[i] = img_entry(i / NA, i % NA);
    CHECK_EQ(qtable_begin(&st, &d), MFLC_OK);
    CHECK_EQ(qtable_queue_update(&st, 3, 1, 111), MFLC_OK); /* during reception */
    mirror[3 * NA + 1] = 111;
    CHECK(!qtable_tick_boundary(&st));                       /* applied to the old table and logged */
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_OK);
    CHECK_EQ(qtable_queue_update(&st, 4, 2, 222), MFLC_OK); /* between COMMIT and the swap */
    mirror[4 * NA + 2] = 222;
    CHECK_EQ(qtable_queue_update(&st, 3, 1, 112), MFLC_OK); /* a later value of the same entry */
    mirror[3 * NA + 1] = 112;
    CHECK(qtable_tick_boundary(&st));
    CHECK_EQ(qtable_content_crc(&st), mirror_crc(mirror));
    qtable_identity_t id;
    qtable_identity(&st, &id);
    CHECK_EQ(id.version, 1);
    CHECK(id.crc32 != qtable_content_crc(&st)); /* the declared CRC is the image's, the content moved on */
    /* pending updates are applied on request (a TABLE_QUERY), not only at a tick boundary */
    CHECK_EQ(qtable_queue_update(&st, 7, 0, -5), MFLC_OK);
    mirror[7 * NA] = -5;
    qtable_apply_pending(&st);
    CHECK_EQ(qtable_content_crc(&st), mirror_crc(mirror));
    /* the log is bounded: an update that could not be replayed is refused, not lost */
    qtable_desc_t d2 = make_dense(2, 6);
    CHECK_EQ(qtable_begin(&st, &d2), MFLC_OK);
    unsigned accepted = 0, refused = 0;
    for (uint32_t i = 0; i < QTABLE_LOG_LEN + 8u; i++) {
        int rc = qtable_queue_update(&st, i % NS, 0, (int16_t)i);
        accepted += rc == MFLC_OK;
        refused += rc == MFLC_ERR_NOSPACE;
        if (rc == MFLC_OK) mirror[(i % NS) * NA] = (int16_t)i;
        if (i % 4u == 3u) CHECK(!qtable_tick_boundary(&st));
    }
    CHECK_EQ(accepted, QTABLE_LOG_LEN);
    CHECK_EQ(refused, 8);
    for (uint32_t i = 0; i < NS * NA; i++) {
        uint32_t s = i / NA;
        bool updated = i % NA == 0 && s < QTABLE_LOG_LEN;
        if (!updated) mirror[i] = img_entry(s, i % NA);
    }
    CHECK_EQ(send_all(&st, img, IMG), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_OK);
    CHECK(qtable_tick_boundary(&st));
    CHECK_EQ(qtable_content_crc(&st), mirror_crc(mirror));
    CHECK_EQ(st.update_errors, 0);
    CHECK_EQ(qtable_queue_update(&st, 0, 0, 1), MFLC_OK); /* no reception: the queue alone limits */
}

/* ---- sparse (compact) form: the D2 drone table, 11^4 states x 11 actions ---- */
enum { SNS = 14641, SNA = 11, KEY = 2, STRIDE = 24 }; /* 14,641 states: a uint16 key, no padding */

static void test_sparse_basics(void)
{
    CHECK_EQ(qtable_sparse_stride(SNS, SNA), STRIDE);
    CHECK_EQ(qtable_sparse_stride(65536, 9), 20);
    CHECK_EQ(qtable_sparse_stride(65537, 9), 22); /* a state index beyond 16 bits: a uint32 key */
    CHECK_EQ(qtable_sparse_stride(1u << 20, 6), 16);
    static _Alignas(4) int16_t sa[8 * STRIDE / 2], sb[8 * STRIDE / 2];
    qtable_store_t st;
    qtable_config_t c = {2, QTABLE_KIND_SPARSE, 12, SNS, SNA, -100, 0xABCDu, {sa, sb}, sizeof sa};
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    CHECK_EQ(qtable_capacity(&st), 8);
    int16_t v = 0;
    CHECK_EQ(qtable_get(&st, 14640, 10, &v), MFLC_OK);
    CHECK_EQ(v, -100); /* absent state: default */
    const int16_t *row = qtable_row(&st, 777);
    CHECK(row != NULL);
    CHECK_EQ(row[0], -100);
    CHECK_EQ(row[10], -100);
    /* inserts out of order; lookups find every one */
    const uint32_t keys[8] = {9000, 3, 14640, 42, 0, 500, 7000, 1};
    for (int i = 0; i < 8; i++) CHECK_EQ(qtable_set_entry(&st, keys[i], (uint32_t)i, (int16_t)(i * 10)), MFLC_OK);
    for (int i = 0; i < 8; i++) {
        CHECK_EQ(qtable_get(&st, keys[i], (uint32_t)i, &v), MFLC_OK);
        CHECK_EQ(v, i * 10);
        CHECK_EQ(qtable_get(&st, keys[i], (uint32_t)(i + 1) % SNA, &v), MFLC_OK);
        CHECK_EQ(v, -100); /* the rest of an inserted row is the default */
    }
    qtable_identity_t id;
    qtable_identity(&st, &id);
    CHECK_EQ(id.n_records, 8);
    /* full: a 9th distinct state is an error value; existing rows still update; default needs no room */
    CHECK_EQ(qtable_set_entry(&st, 12, 0, 5), MFLC_ERR_NOSPACE);
    CHECK_EQ(qtable_set_entry(&st, 12, 0, -100), MFLC_OK);
    CHECK_EQ(qtable_set_entry(&st, 42, 5, 555), MFLC_OK);
    CHECK_EQ(qtable_get(&st, 42, 5, &v), MFLC_OK);
    CHECK_EQ(v, 555);
    CHECK_EQ(qtable_get(&st, 12, 0, &v), MFLC_OK);
    CHECK_EQ(v, -100);
    CHECK_EQ(qtable_set_entry(&st, SNS, 0, 5), MFLC_ERR_RANGE);
    /* a queued update that does not fit is counted, not lost silently */
    CHECK_EQ(qtable_queue_update(&st, 13, 0, 5), MFLC_OK);
    CHECK(!qtable_tick_boundary(&st));
    CHECK_EQ(st.update_errors, 1);
}

/* More states than a uint16 key holds: uint32 keys, the same lookups and inserts across the 16-bit boundary. */
static void test_sparse_wide_keys(void)
{
    enum { WNS = 200000, WNA = 3, WSTRIDE = 10 };
    CHECK_EQ(qtable_sparse_stride(WNS, WNA), WSTRIDE);
    static _Alignas(4) int16_t sa[6 * WSTRIDE / 2], sb[6 * WSTRIDE / 2];
    qtable_store_t st;
    qtable_config_t c = {0, QTABLE_KIND_SPARSE, 12, WNS, WNA, 7, 0u, {sa, sb}, sizeof sa};
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    CHECK_EQ(qtable_capacity(&st), 6);
    const uint32_t keys[6] = {199999, 65536, 65535, 0, 131072, 65537};
    for (int i = 0; i < 6; i++) CHECK_EQ(qtable_set_entry(&st, keys[i], (uint32_t)i % WNA, (int16_t)(i + 100)), MFLC_OK);
    int16_t v = 0;
    for (int i = 0; i < 6; i++) {
        CHECK_EQ(qtable_get(&st, keys[i], (uint32_t)i % WNA, &v), MFLC_OK);
        CHECK_EQ(v, i + 100);
    }
    CHECK_EQ(qtable_get(&st, 1, 0, &v), MFLC_OK); /* 65537 & 0xFFFF: a truncated key would find this */
    CHECK_EQ(v, 7);
    CHECK_EQ(qtable_set_entry(&st, 2, 0, 1), MFLC_ERR_NOSPACE);
}

/* Build a sparse image of n records with keys k_i, entries e(i, a); returns its size in bytes. */
static uint32_t make_sparse_image(uint8_t *out, const uint32_t *keys, uint32_t n)
{
    memset(out, 0, (size_t)n * STRIDE);
    for (uint32_t i = 0; i < n; i++) {
        uint8_t *r = out + i * STRIDE;
        r[0] = (uint8_t)keys[i]; r[1] = (uint8_t)(keys[i] >> 8);
        for (uint32_t a = 0; a < SNA; a++) {
            uint16_t e = (uint16_t)(int16_t)(int)(i * 100 + a - 300);
            r[KEY + 2 * a] = (uint8_t)e;
            r[KEY + 1 + 2 * a] = (uint8_t)(e >> 8);
        }
    }
    return n * STRIDE;
}

static void test_sparse_transfer(void)
{
    static _Alignas(4) int16_t sa[64 * STRIDE / 2], sb[64 * STRIDE / 2];
    static uint8_t simg[64 * STRIDE];
    qtable_store_t st;
    qtable_config_t c = {2, QTABLE_KIND_SPARSE, 12, SNS, SNA, 0, 0xABCDu, {sa, sb}, sizeof sa};
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    const uint32_t keys[20] = {1, 5, 9, 100, 101, 102, 500, 900, 1000, 1200, 2000, 3000, 4000, 5000, 6000, 7000, 8000,
                               9000, 14000, 14640};
    uint32_t bytes = make_sparse_image(simg, keys, 20); /* 480 bytes */
    qtable_desc_t d = {2, QTABLE_KIND_SPARSE, 12, SNS, SNA, -5, 20, 0xABCDu, 1, crc32_compute(simg, bytes)};
    CHECK_EQ(qtable_begin(&st, &d), MFLC_OK);
    CHECK_EQ(send_all(&st, simg, bytes), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_OK);
    CHECK(qtable_tick_boundary(&st));
    int16_t v = 0;
    CHECK_EQ(qtable_get(&st, 9000, 3, &v), MFLC_OK);
    CHECK_EQ(v, 17 * 100 + 3 - 300);
    CHECK_EQ(qtable_get(&st, 9001, 3, &v), MFLC_OK);
    CHECK_EQ(v, -5); /* the descriptor's default for absent states */
    CHECK_EQ(qtable_row(&st, 2)[0], -5);
    /* unsorted keys: refused at commit */
    const uint32_t unsorted[3] = {5, 4, 6};
    bytes = make_sparse_image(simg, unsorted, 3);
    qtable_desc_t du = {2, QTABLE_KIND_SPARSE, 12, SNS, SNA, 0, 3, 0xABCDu, 2, crc32_compute(simg, bytes)};
    CHECK_EQ(qtable_begin(&st, &du), MFLC_OK);
    CHECK_EQ(send_all(&st, simg, bytes), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_ERR_RANGE);
    CHECK(!qtable_tick_boundary(&st));
    /* key out of range: refused */
    const uint32_t outr[2] = {5, SNS};
    bytes = make_sparse_image(simg, outr, 2);
    du.n_records = 2;
    du.crc32 = crc32_compute(simg, bytes);
    CHECK_EQ(qtable_begin(&st, &du), MFLC_OK);
    CHECK_EQ(send_all(&st, simg, bytes), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_ERR_RANGE);
    /* the same key twice: refused */
    const uint32_t twice[2] = {6, 6};
    bytes = make_sparse_image(simg, twice, 2);
    du.crc32 = crc32_compute(simg, bytes);
    CHECK_EQ(qtable_begin(&st, &du), MFLC_OK);
    CHECK_EQ(send_all(&st, simg, bytes), MFLC_OK);
    CHECK_EQ(qtable_commit(&st), MFLC_ERR_RANGE);
    /* more records than the capacity: refused at begin */
    du.n_records = 65;
    CHECK_EQ(qtable_begin(&st, &du), MFLC_ERR_NOSPACE);
    du.n_records = SNS + 1;
    CHECK_EQ(qtable_begin(&st, &du), MFLC_ERR_DIMS);
    qtable_identity_t id;
    qtable_identity(&st, &id);
    CHECK_EQ(id.version, 1);
    CHECK_EQ(id.n_records, 20);
}

/* Lossless: after the same random updates, the sparse store reads exactly like a dense table. */
static void test_sparse_equals_dense(void)
{
    static _Alignas(4) int16_t sa[400 * STRIDE / 2], sb[400 * STRIDE / 2];
    static int16_t ref[SNS][SNA];
    qtable_store_t st;
    qtable_config_t c = {2, QTABLE_KIND_SPARSE, 12, SNS, SNA, 0, 0, {sa, sb}, sizeof sa};
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    memset(ref, 0, sizeof ref);
    uint32_t x = 1u, errs = 0;
    for (int k = 0; k < 3000; k++) {
        x = x * 1664525u + 1013904223u;
        uint32_t s = (x >> 8) % 350u * 41u; /* 350 distinct states spread over the space */
        uint32_t a = (x >> 3) % SNA;
        int16_t val = (int16_t)(x >> 16);
        ref[s][a] = val;
        errs += qtable_set_entry(&st, s, a, val) != MFLC_OK;
    }
    CHECK_EQ(errs, 0);
    unsigned diff = 0;
    for (uint32_t s = 0; s < SNS; s++) {
        const int16_t *row = qtable_row(&st, s);
        for (uint32_t a = 0; a < SNA; a++) diff += row[a] != ref[s][a];
    }
    CHECK_EQ(diff, 0);
}

/* Property: under random begin / chunk / commit / abort / boundary sequences with stale versions, wrong
 * hashes, wrong CRCs and bytes corrupted in transit, the active table is always exactly the image its
 * identity names (its CRC matches), its version never decreases, and tables do get swapped in. */
static void test_random_transfers_never_corrupt(void)
{
    static uint8_t pimg[IMG];
    qtable_store_t st;
    qtable_config_t c = dense_cfg();
    CHECK_EQ(qtable_init(&st, &c), MFLC_OK);
    uint32_t x = 12345u, last_version = 0, violations = 0, swaps = 0;
#define NEXT() (x = x * 1664525u + 1013904223u, x >> 8)
    for (int round = 0; round < 20000; round++) {
        uint32_t op = NEXT() % 8u;
        if (op == 0) {
            for (uint32_t i = 0; i < IMG; i++) pimg[i] = (uint8_t)NEXT();
            qtable_identity_t id;
            qtable_identity(&st, &id);
            qtable_desc_t d = {7, QTABLE_KIND_DENSE, 12, NS, NA, 0, 0, HASH, id.version + NEXT() % 3u, crc32_compute(pimg, IMG)};
            if (NEXT() % 4u == 0) d.crc32 ^= 1u << (NEXT() % 32u);
            if (NEXT() % 8u == 0) d.disc_hash ^= 4u;
            (void)!qtable_begin(&st, &d);
        } else if (op <= 2) {
            uint32_t i = NEXT() % (NCH + 1u);
            uint32_t off = i * QTABLE_CHUNK_BYTES + (NEXT() % 8u == 0 ? 2u : 0u);
            uint8_t tmp[QTABLE_CHUNK_BYTES];
            uint32_t len = off < IMG ? (IMG - off < QTABLE_CHUNK_BYTES ? IMG - off : QTABLE_CHUNK_BYTES) : 4u;
            memcpy(tmp, pimg + (off < IMG ? off : 0u), off < IMG ? len : 4u);
            if (NEXT() % 6u == 0) tmp[NEXT() % len] ^= 0x40u;
            (void)!qtable_write_chunk(&st, off, tmp, len);
        } else if (op == 3) {
            (void)!send_all(&st, pimg, IMG);
        } else if (op == 4) {
            (void)!qtable_commit(&st);
        } else if (op == 5 && NEXT() % 4u == 0) {
            qtable_abort(&st);
        } else {
            swaps += qtable_tick_boundary(&st);
        }
        qtable_identity_t id;
        qtable_identity(&st, &id);
        if (crc32_compute(qtable_row(&st, 0), IMG) != id.crc32 || id.version < last_version) violations++;
        last_version = id.version;
    }
#undef NEXT
    CHECK_EQ(violations, 0);
    CHECK(swaps > 50);
}

int main(void)
{
    RUN_TEST(test_init);
    RUN_TEST(test_good_table_swaps_at_boundary);
    RUN_TEST(test_bad_tables_never_active);
    RUN_TEST(test_chunk_bounds);
    RUN_TEST(test_half_received);
    RUN_TEST(test_single_entry_updates);
    RUN_TEST(test_updates_and_transfers_in_any_order);
    RUN_TEST(test_sparse_basics);
    RUN_TEST(test_sparse_wide_keys);
    RUN_TEST(test_sparse_transfer);
    RUN_TEST(test_sparse_equals_dense);
    RUN_TEST(test_random_transfers_never_corrupt);
    return CHECK_DONE();
}
