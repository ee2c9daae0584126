/* qtable.c - double-buffered Q-table store (dense and sparse images); see qtable.h for the contract. */
#include "qtable.h"

#include <string.h>

#include "crc32.h"

#if defined(__BYTE_ORDER__) && defined(__ORDER_LITTLE_ENDIAN__) && (__BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__)
#error "qtable images are little-endian and used in place: a big-endian target needs byte swapping here"
#endif

void qtable_apply_pending(qtable_store_t *st);

/* Bytes of slot storage the image of descriptor-like dims needs. */
static uint64_t image_bytes(uint8_t kind, uint32_t n_states, uint16_t n_actions, uint32_t n_records)
{
    if (kind == QTABLE_KIND_DENSE) return (uint64_t)n_states * n_actions * 2u;
    return (uint64_t)n_records * qtable_sparse_stride(n_states, n_actions);
}

static uint8_t *slot_bytes_ptr(const qtable_store_t *st, uint8_t slot)
{
    return (uint8_t *)st->cfg.slot[slot];
}

static uint32_t sparse_stride(const qtable_store_t *st)
{
    return qtable_sparse_stride(st->cfg.n_states, st->cfg.n_actions);
}

/* Key of sparse record i in a slot (little-endian, 2 or 4 bytes). */
static uint32_t sparse_key(const qtable_store_t *st, uint8_t slot, uint32_t i)
{
    uint32_t k = 0u;
    memcpy(&k, slot_bytes_ptr(st, slot) + (size_t)i * sparse_stride(st), qtable_sparse_key_bytes(st->cfg.n_states));
    return k;
}

/* Entries of sparse record i in a slot. */
static int16_t *sparse_row(const qtable_store_t *st, uint8_t slot, uint32_t i)
{
    return (int16_t *)(void *)(slot_bytes_ptr(st, slot) + (size_t)i * sparse_stride(st) +
                               qtable_sparse_key_bytes(st->cfg.n_states));
}

/* Binary search: index of the first record with key >= state; *found tells equality. */
static uint32_t sparse_find(const qtable_store_t *st, uint8_t slot, uint32_t state, bool *found)
{
    uint32_t lo = 0u, hi = st->desc[slot].n_records;
    while (lo < hi) {
        uint32_t mid = lo + (hi - lo) / 2u;
        if (sparse_key(st, slot, mid) < state) lo = mid + 1u;
        else hi = mid;
    }
    *found = lo < st->desc[slot].n_records && sparse_key(st, slot, lo) == state;
    return lo;
}

/* Initialise the store with the built-in table in slot 0. */
int qtable_init(qtable_store_t *st, const qtable_config_t *cfg)
{
    if (cfg == NULL || cfg->slot[0] == NULL || cfg->slot[1] == NULL) return MFLC_ERR_ARG;
    if (((uintptr_t)cfg->slot[0] & 3u) != 0u || ((uintptr_t)cfg->slot[1] & 3u) != 0u) return MFLC_ERR_ARG;
    if (cfg->kind > QTABLE_KIND_SPARSE || cfg->frac_bits > 15u || cfg->n_states == 0u || cfg->n_actions == 0u ||
        cfg->n_actions > QTABLE_MAX_ACTIONS) {
        return MFLC_ERR_ARG;
    }
    if (cfg->kind == QTABLE_KIND_DENSE) {
        if (image_bytes(cfg->kind, cfg->n_states, cfg->n_actions, 0u) > cfg->slot_bytes) return MFLC_ERR_NOSPACE;
    } else if (cfg->slot_bytes < qtable_sparse_stride(cfg->n_states, cfg->n_actions)) {
        return MFLC_ERR_NOSPACE;
    }
    if (st == NULL) return MFLC_OK; /* the configuration checked, nothing built */
    memset(st, 0, sizeof *st);
    st->cfg = *cfg;
    for (uint32_t a = 0u; a < QTABLE_MAX_ACTIONS; a++) st->default_row[a] = cfg->initial_value;

    qtable_desc_t *d = &st->desc[0];
    d->table_id = cfg->table_id;
    d->kind = cfg->kind;
    d->frac_bits = cfg->frac_bits;
    d->n_states = cfg->n_states;
    d->n_actions = cfg->n_actions;
    d->default_value = cfg->initial_value;
    d->disc_hash = cfg->disc_hash;
    d->version = 0u;
    d->n_records = 0u;
    if (cfg->kind == QTABLE_KIND_DENSE) {
        int16_t *e = (int16_t *)cfg->slot[0];
        size_t n = (size_t)cfg->n_states * cfg->n_actions;
        for (size_t i = 0; i < n; i++) e[i] = cfg->initial_value;
        d->crc32 = crc32_compute(cfg->slot[0], n * 2u);
    } else {
        d->crc32 = crc32_compute(cfg->slot[0], 0u);
    }
    st->active = 0u;
    st->rx = QTABLE_RX_IDLE;
    return MFLC_OK;
}

/* Rows a slot can hold. */
uint32_t qtable_capacity(const qtable_store_t *st)
{
    if (st->cfg.kind == QTABLE_KIND_DENSE) return st->cfg.n_states;
    size_t cap = st->cfg.slot_bytes / sparse_stride(st);
    return cap > UINT32_MAX ? UINT32_MAX : (uint32_t)cap;
}

/* Validate a descriptor and start receiving into the staging slot. */
int qtable_begin(qtable_store_t *st, const qtable_desc_t *desc)
{
    if (st == NULL || desc == NULL) return MFLC_ERR_ARG;
    if (desc->table_id != st->cfg.table_id) return MFLC_ERR_ARG;
    if (desc->kind != st->cfg.kind || desc->n_states != st->cfg.n_states || desc->n_actions != st->cfg.n_actions) {
        return MFLC_ERR_DIMS;
    }
    if (desc->kind == QTABLE_KIND_DENSE && desc->n_records != 0u) return MFLC_ERR_DIMS;
    if (desc->kind == QTABLE_KIND_SPARSE && desc->n_records > desc->n_states) return MFLC_ERR_DIMS;
    if (desc->frac_bits != st->cfg.frac_bits) return MFLC_ERR_QFORMAT;
    if (desc->disc_hash != st->cfg.disc_hash) return MFLC_ERR_HASH;
    if (desc->version <= st->desc[st->active].version) return MFLC_ERR_VERSION;
    uint64_t bytes = image_bytes(desc->kind, desc->n_states, desc->n_actions, desc->n_records);
    if (bytes > st->cfg.slot_bytes) return MFLC_ERR_NOSPACE;
    uint64_t granules = (bytes + QTABLE_GRANULE_BYTES - 1u) / QTABLE_GRANULE_BYTES;
    if (granules > QTABLE_MAX_GRANULES) return MFLC_ERR_NOSPACE;

    /* updates queued before the transfer began are the host's past: its image holds them */
    qtable_apply_pending(st);
    uint8_t staging = (uint8_t)(1u - st->active);
    st->desc[staging] = *desc;
    st->rx_bytes = (uint32_t)bytes;
    st->rx_granules = (uint32_t)granules;
    memset(st->granule_seen, 0, sizeof st->granule_seen);
    st->log_count = 0u;
    st->rx = QTABLE_RX_RECEIVING;
    return MFLC_OK;
}

/* Store one chunk into the staging slot. */
int qtable_write_chunk(qtable_store_t *st, uint32_t offset_bytes, const uint8_t *data, size_t len)
{
    if (st == NULL) return MFLC_ERR_ARG;
    if (st->rx != QTABLE_RX_RECEIVING) return MFLC_ERR_STATE;
    if (data == NULL) return MFLC_ERR_ARG;
    if ((offset_bytes % QTABLE_GRANULE_BYTES) != 0u || offset_bytes >= st->rx_bytes) return MFLC_ERR_RANGE;
    uint32_t remain = st->rx_bytes - offset_bytes;
    if (len == 0u || len > QTABLE_CHUNK_BYTES || len > remain) return MFLC_ERR_RANGE;
    if ((len % QTABLE_GRANULE_BYTES) != 0u && len != remain) return MFLC_ERR_RANGE;
    uint8_t staging = (uint8_t)(1u - st->active);
    memcpy(slot_bytes_ptr(st, staging) + offset_bytes, data, len);
    uint32_t g_end = (uint32_t)((offset_bytes + len + QTABLE_GRANULE_BYTES - 1u) / QTABLE_GRANULE_BYTES);
    for (uint32_t g = offset_bytes / QTABLE_GRANULE_BYTES; g < g_end; g++) {
        st->granule_seen[g / 32u] |= 1u << (g % 32u);
    }
    return MFLC_OK;
}

/* Count of granules not yet received. */
static uint32_t missing_count(const qtable_store_t *st)
{
    uint32_t n = 0u;
    for (uint32_t g = 0u; g < st->rx_granules; g++) {
        if ((st->granule_seen[g / 32u] & (1u << (g % 32u))) == 0u) n++;
    }
    return n;
}

/* Bitmap of missing chunks. */
int qtable_missing(const qtable_store_t *st, uint8_t *bitmap_out, size_t bitmap_cap, uint32_t *n_granules_out,
                   uint32_t *n_missing_out)
{
    if (st == NULL || (bitmap_out == NULL && bitmap_cap > 0u)) return MFLC_ERR_ARG;
    if (st->rx == QTABLE_RX_IDLE) return MFLC_ERR_STATE;
    size_t need = (st->rx_granules + 7u) / 8u;
    if (bitmap_cap < need) return MFLC_ERR_NOSPACE;
    if (need > 0u) memset(bitmap_out, 0, need);
    uint32_t missing = 0u;
    for (uint32_t g = 0u; g < st->rx_granules; g++) {
        bool seen = (st->granule_seen[g / 32u] & (1u << (g % 32u))) != 0u;
        if (st->rx == QTABLE_RX_READY) seen = true;
        if (!seen) {
            bitmap_out[g / 8u] = (uint8_t)(bitmap_out[g / 8u] | (1u << (g % 8u)));
            missing++;
        }
    }
    if (n_granules_out != NULL) *n_granules_out = st->rx_granules;
    if (n_missing_out != NULL) *n_missing_out = missing;
    return MFLC_OK;
}

/* Sparse image well-formedness: strictly ascending keys < n_states. */
static bool sparse_valid(const qtable_store_t *st, uint8_t slot)
{
    const qtable_desc_t *d = &st->desc[slot];
    for (uint32_t i = 0u; i < d->n_records; i++) {
        uint32_t k = sparse_key(st, slot, i);
        if (k >= d->n_states) return false;
        if (i > 0u && k <= sparse_key(st, slot, i - 1u)) return false;
    }
    return true;
}

/* Verify completeness and CRC, stage for the next tick boundary. */
int qtable_commit(qtable_store_t *st)
{
    if (st == NULL) return MFLC_ERR_ARG;
    if (st->rx != QTABLE_RX_RECEIVING) return MFLC_ERR_STATE;
    if (missing_count(st) != 0u) return MFLC_ERR_STATE;
    uint8_t staging = (uint8_t)(1u - st->active);
    if (crc32_compute(st->cfg.slot[staging], st->rx_bytes) != st->desc[staging].crc32) {
        qtable_abort(st);
        return MFLC_ERR_CRC;
    }
    if (st->desc[staging].kind == QTABLE_KIND_SPARSE && !sparse_valid(st, staging)) {
        qtable_abort(st);
        return MFLC_ERR_RANGE;
    }
    st->rx = QTABLE_RX_READY;
    return MFLC_OK;
}

/* Drop any reception. */
void qtable_abort(qtable_store_t *st)
{
    st->rx = QTABLE_RX_IDLE;
    st->log_count = 0u;
}

/* Reception state. */
uint8_t qtable_rx_state(const qtable_store_t *st)
{
    return st->rx;
}

/* Write one entry into the active slot (dense in place; sparse insert if absent). */
static int apply_entry(qtable_store_t *st, uint32_t state, uint32_t action, int16_t value)
{
    uint8_t s = st->active;
    const qtable_desc_t *d = &st->desc[s];
    if (state >= d->n_states || action >= d->n_actions) return MFLC_ERR_RANGE;
    if (d->kind == QTABLE_KIND_DENSE) {
        ((int16_t *)st->cfg.slot[s])[(size_t)state * d->n_actions + action] = value;
        st->updates++;
        return MFLC_OK;
    }
    bool found;
    uint32_t i = sparse_find(st, s, state, &found);
    if (!found) {
        if (value == d->default_value) {
            st->updates++; /* absent already reads the default: nothing to store */
            return MFLC_OK;
        }
        uint32_t n = d->n_records;
        if (n >= qtable_capacity(st)) return MFLC_ERR_NOSPACE;
        uint32_t stride = sparse_stride(st);
        uint8_t *base = slot_bytes_ptr(st, s);
        memmove(base + (size_t)(i + 1u) * stride, base + (size_t)i * stride, (size_t)(n - i) * stride);
        memcpy(base + (size_t)i * stride, &state, qtable_sparse_key_bytes(st->cfg.n_states)); /* little-endian */
        int16_t *row = sparse_row(st, s, i);
        for (uint32_t a = 0u; a < d->n_actions; a++) row[a] = d->default_value;
        st->desc[s].n_records = n + 1u;
    }
    sparse_row(st, s, i)[action] = value;
    st->updates++;
    return MFLC_OK;
}

/* Apply the queued updates to the active table (and keep them in the log while receiving). */
void qtable_apply_pending(qtable_store_t *st)
{
    while (st->q_count > 0u) {
        const qtable_update_t *u = &st->queue[st->q_head];
        if (apply_entry(st, u->state, u->action, u->value) != MFLC_OK) st->update_errors++;
        if (st->rx != QTABLE_RX_IDLE && st->log_count < QTABLE_LOG_LEN) {
            st->log[st->log_count++] = *u; /* room is checked when the update is queued */
        }
        st->q_head = (uint8_t)((st->q_head + 1u) % QTABLE_QUEUE_LEN);
        st->q_count--;
    }
}

/* Apply the queue, then swap in a ready table and replay the log onto it. */
bool qtable_tick_boundary(qtable_store_t *st)
{
    if (st->q_count > 0u) qtable_apply_pending(st);
    if (st->rx != QTABLE_RX_READY) return false;
    uint8_t staging = (uint8_t)(1u - st->active);
    for (uint32_t a = 0u; a < QTABLE_MAX_ACTIONS; a++) st->default_row[a] = st->desc[staging].default_value;
    st->active = staging; /* the atomic flip: one byte store */
    st->rx = QTABLE_RX_IDLE;
    st->updates = 0u;
    st->swaps++;
    for (uint32_t i = 0u; i < st->log_count; i++) {
        const qtable_update_t *u = &st->log[i];
        if (apply_entry(st, u->state, u->action, u->value) != MFLC_OK) st->update_errors++;
    }
    st->log_count = 0u;
    return true;
}

/* CRC-32 of the active image. */
uint32_t qtable_content_crc(const qtable_store_t *st)
{
    const qtable_desc_t *d = &st->desc[st->active];
    uint64_t n = image_bytes(d->kind, d->n_states, d->n_actions, d->n_records);
    return crc32_compute(st->cfg.slot[st->active], (size_t)n);
}

/* Immediate single-entry update. */
int qtable_set_entry(qtable_store_t *st, uint32_t state, uint32_t action, int16_t value)
{
    if (st == NULL) return MFLC_ERR_ARG;
    return apply_entry(st, state, action, value);
}

/* Queue a single-entry update for the next boundary. */
int qtable_queue_update(qtable_store_t *st, uint32_t state, uint32_t action, int16_t value)
{
    if (st == NULL) return MFLC_ERR_ARG;
    if (state >= st->cfg.n_states || action >= st->cfg.n_actions) return MFLC_ERR_RANGE;
    if (st->q_count >= QTABLE_QUEUE_LEN) return MFLC_ERR_NOSPACE;
    if (st->rx != QTABLE_RX_IDLE && (uint32_t)st->log_count + st->q_count >= QTABLE_LOG_LEN) return MFLC_ERR_NOSPACE;
    qtable_update_t *u = &st->queue[(st->q_head + st->q_count) % QTABLE_QUEUE_LEN];
    u->state = state;
    u->action = (uint16_t)action;
    u->value = value;
    st->q_count++;
    return MFLC_OK;
}

/* Row of the active table. */
const int16_t *qtable_row(const qtable_store_t *st, uint32_t state)
{
    if (st == NULL) return NULL;
    uint8_t s = st->active;
    const qtable_desc_t *d = &st->desc[s];
    if (state >= d->n_states) return NULL;
    if (d->kind == QTABLE_KIND_DENSE) return (const int16_t *)st->cfg.slot[s] + (size_t)state * d->n_actions;
    bool found;
    uint32_t i = sparse_find(st, s, state, &found);
    return found ? sparse_row(st, s, i) : st->default_row;
}

/* One entry of the active table. */
int qtable_get(const qtable_store_t *st, uint32_t state, uint32_t action, int16_t *value_out)
{
    if (st == NULL || value_out == NULL) return MFLC_ERR_ARG;
    const int16_t *row = qtable_row(st, state);
    if (row == NULL || action >= st->desc[st->active].n_actions) return MFLC_ERR_RANGE;
    *value_out = row[action];
    return MFLC_OK;
}

/* Identity of the active table. */
void qtable_identity(const qtable_store_t *st, qtable_identity_t *out)
{
    const qtable_desc_t *d = &st->desc[st->active];
    out->table_id = d->table_id;
    out->kind = d->kind;
    out->version = d->version;
    out->crc32 = d->crc32;
    out->updates = st->updates;
    out->n_records = d->kind == QTABLE_KIND_DENSE ? d->n_states : d->n_records;
}
