/* qtable.h - double-buffered Q-table store: background reception, verification, atomic swap at tick boundary. */
#ifndef MFLC_QTABLE_H
#define MFLC_QTABLE_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "mflc_err.h"

/*
 * Table images (what the host sends, byte for byte; the CRC-32 of the descriptor covers exactly these
 * bytes; all integers little-endian - the image is used in place, so the core requires a little-endian
 * target, which every supported one is):
 *
 *   DENSE  (kind 0): n_states * n_actions int16 entries, row-major: entry (s, a) at byte 2*(s*n_actions + a).
 *                    Image size 2 * n_states * n_actions. n_records must be 0.
 *
 *   SPARSE (kind 1): the compact form for state spaces too large to hold dense. n_records records sorted by
 *                    strictly ascending state index; each record is
 *                        state | int16 q[n_actions]
 *                    where state is a uint16 when n_states <= 65,536 and a uint32 otherwise (little-endian,
 *                    read with memcpy), with no padding: stride = 2 or 4 + 2*n_actions (the entries stay
 *                    2-byte aligned in a 4-byte aligned slot). Every state without a
 *                    record reads default_value for all its actions. Lookup is a binary search
 *                    (log2(capacity) probes, <= 10 for 1024 records); a single-entry update to an absent
 *                    state inserts a record (memmove of the tail; MFLC_ERR_NOSPACE when full).
 *
 * Why this compact form: D2's drone (Table 3.5, x, y in -10..10 step 2 -> 11 points each, v likewise,
 * theta_T 11 actions) has 11^4 = 14,641 states for (x, y, vx, vy) -> 161,051 entries = 322 KB per dense
 * int16 table, x3 tables x2 buffers = 1.9 MB against the F405's 192 KB. But a 3000-episode run renews
 * targets once a second, so at most 90,000 decisions and far fewer distinct states are ever visited;
 * every unvisited row still holds its initial value. Storing only rows that differ from the initial value
 * is LOSSLESS: get(s, a) equals the host's dense table for every (s, a), so greedy/epsilon/roulette select
 * exactly as with the dense table and learning is unchanged, as long as the visited rows fit. Quantising
 * entries to int8 or factorising the table per axis would change the values and the learned behaviour;
 * this form does not. Sizes (14,641 states, n_actions = 11 -> a uint16 key, stride 24 bytes):
 *     capacity  682 records: 16,384 bytes per slot; 3 tables x 2 slots = 96 KB (the firmware's APP_SLOT_BYTES)
 *     capacity 1024 records: 24,576 bytes per slot; 3 tables x 2 slots = 144 KB (would need CCM + SRAM)
 * The capacity is the caller's slot size / stride; running out is an error value, never a silent loss.
 *
 * Reception (background, main loop): qtable_begin(desc) validates the descriptor against the store's
 * expected table, then the image arrives as chunks at granule-aligned offsets (QTABLE_GRANULE_BYTES), each a
 * whole number of granules (the last one may end with the image) and at most QTABLE_CHUNK_BYTES, in any
 * order, repeats and overlaps allowed (a noisy link wants small chunks, a clean one large); qtable_missing()
 * reports a bitmap of absent granules; qtable_commit() requires every granule and a matching CRC-32 (sparse:
 * also well-formed records) and marks the staging slot ready. qtable_tick_boundary() - called by the
 * scheduler only between ticks - first applies the queued single-entry updates to the active table, then,
 * if a staged table is ready, flips the active index (one byte write), so a table completed mid-tick is used
 * from the next tick and a half-received or corrupt table is never used.
 *
 * Updates and transfers in any order (no update is lost): updates queued before qtable_begin() are applied to
 * the old table first (the host's image holds them); every update queued after it is applied to the active
 * table and also kept in a log, which is replayed onto the new table right after the flip, so an update sent
 * after the host took its image (while the table is received, after its commit, before the swap) is not lost.
 * Updates are absolute values, so replaying one the new image happens to hold already is harmless. The log holds
 * QTABLE_LOG_LEN updates; qtable_queue_update() refuses (NOSPACE) one that would not fit, so the host hears
 * of it instead of losing it. An update that cannot be applied (sparse table full) counts in
 * update_errors, which the caller reports.
 *
 * Version rule: a table is accepted only if desc.version > the active table's version (uint32, no wrap;
 * the store starts with version 0 = the built-in initial table, so the host's first table is version >= 1).
 *
 * Caller storage: two slots of slot_bytes each, 4-byte aligned; declare them as int16_t arrays, e.g.
 *     static _Alignas(4) int16_t slot_a[N], slot_b[N];
 * (entries are read as int16_t; record keys are accessed with memcpy).
 */

/* Largest reception chunk in bytes (protocol table_chunk_size). */
#define QTABLE_CHUNK_BYTES 512u
/* Reception granule in bytes (protocol table_granule): chunk offsets and lengths are multiples of it. */
#define QTABLE_GRANULE_BYTES 32u
/* Largest image in granules the receiver can track (bitmap in the store): 1024 * 32 = 32 KiB. */
#ifndef QTABLE_MAX_GRANULES
#define QTABLE_MAX_GRANULES 1024u
#endif
/* Largest number of actions per row. */
#define QTABLE_MAX_ACTIONS 64u
/* Depth of the single-entry update queue. */
#define QTABLE_QUEUE_LEN 16u
/* Updates kept during a reception, replayed onto the new table after the flip. */
#define QTABLE_LOG_LEN 32u

/* Table representation. */
enum qtable_kind {
    QTABLE_KIND_DENSE = 0,
    QTABLE_KIND_SPARSE = 1,
};

/* Reception state. */
enum qtable_rx {
    QTABLE_RX_IDLE = 0,      /* nothing staged */
    QTABLE_RX_RECEIVING = 1, /* begin() accepted, chunks arriving */
    QTABLE_RX_READY = 2,     /* committed, waiting for the next tick boundary */
};

/* Descriptor of a table image (sent by the host before the chunks). */
typedef struct {
    uint16_t table_id;     /* which table of the design (e.g. 0 = Q_roll, 1 = Q_pitch ...) */
    uint8_t kind;          /* enum qtable_kind */
    uint8_t frac_bits;     /* fractional bits of the int16 entries (12 = Q3.12) */
    uint32_t n_states;
    uint16_t n_actions;
    int16_t default_value; /* sparse: value of absent entries; dense: ignored */
    uint32_t n_records;    /* sparse: records in the image; dense: 0 */
    uint32_t disc_hash;    /* discretise.h disc_hash() of the axes the table is indexed by */
    uint32_t version;      /* must be newer than the active table's */
    uint32_t crc32;        /* CRC-32 (crc32.h) of the image bytes */
} qtable_desc_t;

/* What the store expects, and its storage. */
typedef struct {
    uint16_t table_id;
    uint8_t kind;
    uint8_t frac_bits;     /* 0..15 */
    uint32_t n_states;
    uint16_t n_actions;    /* 1..QTABLE_MAX_ACTIONS */
    int16_t initial_value; /* content of the built-in initial table (version 0) */
    uint32_t disc_hash;
    void *slot[2];         /* two caller-owned buffers, 4-byte aligned */
    size_t slot_bytes;     /* size of each */
} qtable_config_t;

/* Identity of the active table, for telemetry. */
typedef struct {
    uint16_t table_id;
    uint8_t kind;
    uint32_t version;
    uint32_t crc32;        /* CRC of the image as received (qtable_content_crc() is the CRC of the content now) */
    uint32_t updates;      /* single-entry updates applied since it became active */
    uint32_t n_records;    /* sparse: records in use; dense: n_states */
} qtable_identity_t;

/* A queued single-entry update. */
typedef struct {
    uint32_t state;
    uint16_t action;
    int16_t value;
} qtable_update_t;

/* The store. */
typedef struct {
    qtable_config_t cfg;
    qtable_desc_t desc[2];      /* descriptor of each slot's content; desc[].n_records live for sparse */
    uint32_t updates;           /* updates applied to the active slot */
    uint32_t update_errors;     /* queued updates that could not be applied (sparse full) */
    uint32_t swaps;             /* tables swapped in */
    uint8_t active;             /* index of the active slot */
    uint8_t rx;                 /* enum qtable_rx */
    uint32_t rx_bytes;          /* size of the image being received */
    uint32_t rx_granules;       /* number of granules of that image */
    uint32_t granule_seen[(QTABLE_MAX_GRANULES + 31u) / 32u];
    qtable_update_t queue[QTABLE_QUEUE_LEN];
    uint8_t q_head;
    uint8_t q_count;
    qtable_update_t log[QTABLE_LOG_LEN]; /* updates applied since qtable_begin(), replayed after the flip */
    uint8_t log_count;
    int16_t default_row[QTABLE_MAX_ACTIONS]; /* row returned for absent sparse states */
} qtable_store_t;

/* Initialise the store: slot 0 becomes the active built-in table (version 0, every entry initial_value). With st
 * NULL only cfg is checked (the same errors, nothing written). */
MFLC_WARN_UNUSED int qtable_init(qtable_store_t *st, const qtable_config_t *cfg);

/* Rows a slot can hold: n_states for dense, sparse record capacity for sparse. */
uint32_t qtable_capacity(const qtable_store_t *st);

/* Start receiving a table (between ticks: queued updates are applied to the active table first). Errors: ARG (NULL, wrong table_id), DIMS (kind, n_states, n_actions, or dense
 * with n_records != 0), QFORMAT (frac_bits), HASH (disc_hash), VERSION (not newer), NOSPACE (image larger
 * than a slot, more than QTABLE_MAX_GRANULES granules, or more records than the capacity). Restarts any
 * reception in progress (and its update log); the active table is untouched. */
MFLC_WARN_UNUSED int qtable_begin(qtable_store_t *st, const qtable_desc_t *desc);

/* Store one chunk at offset_bytes (a multiple of QTABLE_GRANULE_BYTES) of len bytes (1..QTABLE_CHUNK_BYTES,
 * a multiple of QTABLE_GRANULE_BYTES unless the chunk ends the image). Errors: STATE (not receiving), RANGE
 * (misaligned, out of bounds or wrong length), ARG (NULL data). */
MFLC_WARN_UNUSED int qtable_write_chunk(qtable_store_t *st, uint32_t offset_bytes, const uint8_t *data,
                                        size_t len);

/* Bitmap of missing granules: bit i (byte i/8, bit i%8, LSB first) set = granule i not yet received.
 * Writes ceil(n_granules/8) bytes; *n_granules_out and *n_missing_out may be NULL. Errors: STATE (idle),
 * NOSPACE (bitmap_cap too small). */
MFLC_WARN_UNUSED int qtable_missing(const qtable_store_t *st, uint8_t *bitmap_out, size_t bitmap_cap,
                                    uint32_t *n_granules_out, uint32_t *n_missing_out);

/* Verify and stage the received table. Errors: STATE (not receiving, or granules missing: reception
 * continues), CRC (mismatch: the reception is dropped), RANGE (sparse records not strictly ascending,
 * state out of range or pad bytes not zero: dropped). */
MFLC_WARN_UNUSED int qtable_commit(qtable_store_t *st);

/* Drop any reception in progress or staged table. */
void qtable_abort(qtable_store_t *st);

/* Reception state (enum qtable_rx). */
uint8_t qtable_rx_state(const qtable_store_t *st);

/* Between ticks only: apply queued updates, then swap in a ready table and replay the update log onto it.
 * Returns true if it swapped. */
bool qtable_tick_boundary(qtable_store_t *st);

/* Between ticks only: apply the queued updates now (what the next tick boundary would do first), e.g. before
 * reporting the content CRC. */
void qtable_apply_pending(qtable_store_t *st);

/* CRC-32 (crc32.h) of the active table's image as it is now: dense n_states * n_actions entries, sparse its
 * n_records records; equals the host's CRC of the same table. O(image bytes): on request, not per tick. */
uint32_t qtable_content_crc(const qtable_store_t *st);

/* Set one entry of the active table now (call only between ticks). Errors: RANGE, NOSPACE (sparse full). */
MFLC_WARN_UNUSED int qtable_set_entry(qtable_store_t *st, uint32_t state, uint32_t action, int16_t value);

/* Queue one entry update for the next tick boundary. Errors: RANGE (state/action), NOSPACE (queue full, or
 * a reception is in progress and its update log could not keep it). */
MFLC_WARN_UNUSED int qtable_queue_update(qtable_store_t *st, uint32_t state, uint32_t action, int16_t value);

/* Read one entry of the active table. Errors: RANGE, ARG. */
MFLC_WARN_UNUSED int qtable_get(const qtable_store_t *st, uint32_t state, uint32_t action, int16_t *value_out);

/* The n_actions entries of state s in the active table (valid until the next tick boundary or update);
 * NULL if s is out of range. Absent sparse states return the default row. */
const int16_t *qtable_row(const qtable_store_t *st, uint32_t state);

/* Identity of the active table. */
void qtable_identity(const qtable_store_t *st, qtable_identity_t *out);

/* Bytes of a sparse record's state key: 2 when every state index fits in a uint16, else 4. */
static inline uint32_t qtable_sparse_key_bytes(uint32_t n_states)
{
    return n_states <= 65536u ? 2u : 4u;
}

/* Byte stride of a sparse record: its key, then n_actions int16 entries (no padding). */
static inline uint32_t qtable_sparse_stride(uint32_t n_states, uint32_t n_actions)
{
    return qtable_sparse_key_bytes(n_states) + 2u * n_actions;
}

#endif /* MFLC_QTABLE_H */
