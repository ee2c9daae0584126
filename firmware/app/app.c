/* app.c - firmware application core: handshake, the request sequence of protocol v2, parameters, table
 * transfer, modes, idempotent lockstep ticks, the experience ring, the failsafe's clock bound, telemetry. */
#include "app_internal.h"

#include <string.h>

#include "crc32.h"
#include "fixp.h"
#include "port.h"

#ifndef MFLC_BUILD_ID
#define MFLC_BUILD_ID 0u
#endif

_Static_assert(QTABLE_CHUNK_BYTES == MFLC_TABLE_CHUNK_SIZE, "store chunk size must equal the protocol's");
_Static_assert(QTABLE_GRANULE_BYTES == MFLC_TABLE_GRANULE, "store granule must equal the protocol's");
_Static_assert(APP_SLOT_BYTES / QTABLE_GRANULE_BYTES <= QTABLE_MAX_GRANULES, "a slot must fit the receive bitmap");

/* Table slots: 2 per table, zero-initialised (.bss). The universal image keeps them in the 128 KB SRAM
 * (QEMU 7.2's netduinoplus2 has no CCM; see firmware/port/README.md). */
static _Alignas(4) int16_t g_slots[APP_MAX_TABLES * 2u][APP_SLOT_BYTES / 2u];

static void *slot_ptr(unsigned table, unsigned k)
{
    return g_slots[table * 2u + k];
}

static size_t bounded_strlen(const char *s, size_t max)
{
    size_t n = 0;
    while (n < max && s[n] != 0) {
        n++;
    }
    return n;
}

/* ------------------------------------------------------------------------------------------ parameters */

/* Parameter id -> index + 1 (0: none) for ids below 256, filled on first use: app_param() runs several times
 * per tick and a linear search of the schema's list cost hundreds of instructions (docs/BENCHMARKS.md). */
static uint8_t g_param_slot[256];
static bool g_param_slot_ready;

static int param_index(uint16_t id)
{
    if (MFLC_PARAM_COUNT < 255u) {
        if (!g_param_slot_ready) {
            for (unsigned i = 0; i < MFLC_PARAM_COUNT; i++) {
                uint16_t pid = mflc_params[i].id;
                if (pid < 256u && g_param_slot[pid] == 0u) {
                    g_param_slot[pid] = (uint8_t)(i + 1u); /* the first entry of an id, as the search finds */
                }
            }
            g_param_slot_ready = true;
        }
        if (id < 256u) {
            return (int)g_param_slot[id] - 1;
        }
    }
    for (unsigned i = 0; i < MFLC_PARAM_COUNT; i++) {
        if (mflc_params[i].id == id) {
            return (int)i;
        }
    }
    return -1;
}

int32_t app_param(const app_t *a, uint16_t id)
{
    int i = param_index(id);
    return i < 0 ? 0 : a->params[i];
}
#define P(a, id) app_param((a), (id))

q16_t app_from_raw(int32_t v, int32_t div)
{
    if (v > -32768 && v < 32768 && div > 0 && div <= 65536) {
        /* the HIL fields are int16: the same rounding in 32 bits (|n| + div / 2 < 2^31), one hardware divide
         * instead of a 64-bit library division */
        int32_t n32 = v * 65536;
        return (n32 >= 0 ? n32 + div / 2 : n32 - div / 2) / div;
    }
    int64_t n = (int64_t)v * 65536;
    int64_t q = fixp_sdivmod64(n >= 0 ? n + div / 2 : n - div / 2, div, NULL);
    return q16_sat32(q);
}

int16_t app_to_raw16(q16_t v, int32_t mul)
{
    int64_t n = (int64_t)v * mul;
    int64_t q = (n >= 0 ? n + 32768 : n - 32768) / 65536;
    return q16_sat16(q16_sat32(q));
}

/* TEXT.code: the app's event codes are the schema's (enum event; the port's RESET and CLOCK follow them). */
_Static_assert((int)APP_EVT_BOOT == (int)MFLC_EVENT_BOOT && (int)APP_EVT_TABLE_SWAPPED == (int)MFLC_EVENT_TABLE_SWAPPED &&
                   (int)APP_EVT_D1_INIT_TIMEOUT == (int)MFLC_EVENT_D1_INIT_TIMEOUT &&
                   (int)APP_EVT_UPDATE_LOST == (int)MFLC_EVENT_UPDATE_LOST,
               "enum app_event differs from the schema's enum event");

/* ------------------------------------------------------------------------------------------ sending */

/* MFLC_APP_CAN=0 builds an image whose link is serial only (the STM32 serial image, CMakeLists.txt): the CAN
 * paths below are then constant false and the CAN layer is not linked (2.5 KB of flash). */
#ifndef MFLC_APP_CAN
#define MFLC_APP_CAN 1
#endif
#define CAN_ON(a) (MFLC_APP_CAN && (a)->can.on)

/* The transfer in a->can.tx as CAN frames. */
static void can_send_tx(app_t *a)
{
    mflc_can_frame_t f;
    port_can_frame_t pf;
    while (mflc_can_tx_next(&a->can.tx, &f)) {
        pf.id = f.id;
        pf.len = f.len;
        pf.flags = 0;
        memcpy(pf.data, f.data, sizeof pf.data);
        (void)port_can_send(&pf); /* a frame the bus could not take is lost like a frame on a noisy line */
    }
}

static uint8_t can_next_tid(app_t *a)
{
    a->can.tid = (uint8_t)((a->can.tid + 1u) & MFLC_CAN_TAIL_TID);
    return a->can.tid;
}

/* Deferred messages (a free-running tick's records and events, sent after its actuator frame). Serial: their
 * frames back to back. CAN: each as [id][payload length, 2 bytes LE][payload], sent as one transfer each. */
static void flush_later(app_t *a)
{
    if (a->later_len == 0u) {
        return;
    }
    if (!CAN_ON(a)) {
        port_link_write(a->later, a->later_len);
    } else {
        for (uint16_t i = 0; (uint16_t)(i + 3u) <= a->later_len;) {
            uint8_t id = a->later[i];
            uint16_t len = (uint16_t)(a->later[i + 1u] | (a->later[i + 2u] << 8));
            if (mflc_can_tx_begin_payload(&a->can.tx, id, &a->later[i + 3u], len, a->can.node, can_next_tid(a)) > 0) {
                can_send_tx(a);
            }
            i = (uint16_t)(i + 3u + len);
        }
    }
    a->later_len = 0;
}

/* a->out into `later` (CAN layout above); false if it does not fit. */
static bool can_defer(app_t *a)
{
    size_t room = sizeof a->later - a->later_len;
    if (room <= 3u) {
        return false;
    }
    uint8_t *p = a->later + a->later_len;
    int n = mflc_encode_payload(&a->out, p + 3, room - 3u);
    if (n < 0) {
        return false;
    }
    p[0] = a->out.id;
    p[1] = (uint8_t)n;
    p[2] = (uint8_t)((unsigned)n >> 8);
    a->later_len = (uint16_t)(a->later_len + 3u + (unsigned)n);
    return true;
}

void app_send(app_t *a)
{
    if (CAN_ON(a)) {
        if (a->deferring) {
            if (can_defer(a)) {
                return;
            }
            flush_later(a);
        }
        if (mflc_can_tx_begin(&a->can.tx, &a->out, a->can.node, can_next_tid(a)) > 0) {
            can_send_tx(a);
        }
        return;
    }
    if (a->deferring) {
        /* a free-running tick: records and events go out after the actuator frame (which the plant waits
         * for); if they do not fit, they go now, in their order */
        int n = mflc_frame_encode(&a->out, a->later + a->later_len, sizeof a->later - a->later_len);
        if (n > 0) {
            a->later_len = (uint16_t)(a->later_len + n);
            return;
        }
        flush_later(a);
    }
    int n = mflc_frame_encode(&a->out, a->tx, sizeof a->tx);
    if (n > 0) {
        port_link_write(a->tx, (size_t)n);
    }
}

/* a->out in v1 framing (a frozen message for a peer of protocol v1). */
static void send_v1(app_t *a)
{
    if (CAN_ON(a)) {
        app_send(a); /* the CAN mapping is the same in both versions */
        return;
    }
    int n = mflc_frame_encode_v1(&a->out, a->tx, sizeof a->tx);
    if (n > 0) {
        port_link_write(a->tx, (size_t)n);
    }
}

/* The kept actuator frame of the last lockstep tick, sent (again). */
static void send_kept_act(app_t *a)
{
    app_link_t *l = &a->link;
    if (l->act_len == 0u) {
        return;
    }
    if (!CAN_ON(a)) {
        port_link_write(l->act_frame, l->act_len);
    } else if (mflc_can_tx_begin_payload(&a->can.tx, a->can.act_id, l->act_frame, l->act_len, a->can.node,
                                         can_next_tid(a)) > 0) {
        can_send_tx(a);
    }
}

void app_send_act(app_t *a)
{
    /* the actuator frame carries how many EXPERIENCE records exist, so the host sees one it missed */
    uint8_t exp = (uint8_t)a->link.exp_seq;
    switch (a->out.id) {
    case MFLC_MSG_ACT_CART: a->out.u.act_cart.exp_seq = exp; break;
    case MFLC_MSG_ACT_DRONE: a->out.u.act_drone.exp_seq = exp; break;
    case MFLC_MSG_ACT_ROBOT: a->out.u.act_robot.exp_seq = exp; break;
    default: break;
    }
    if (CAN_ON(a)) {
        /* on CAN the payload is kept (a repeat is a new transfer of the same payload) */
        int p = mflc_encode_payload(&a->out, a->link.act_frame, sizeof a->link.act_frame);
        a->link.act_len = p > 0 ? (uint8_t)p : 0u;
        a->can.act_id = a->out.id;
        send_kept_act(a);
    } else {
        /* encoded into the kept buffer and sent from there: a repeated sensor frame is answered without a copy */
        int n = mflc_frame_encode(&a->out, a->link.act_frame, sizeof a->link.act_frame);
        a->link.act_len = n > 0 ? (uint8_t)n : 0u;
        if (n > 0) {
            port_link_write(a->link.act_frame, (size_t)n);
        }
    }
    if (a->deferring) {
        /* free-running: what the tick sent before its actuator frame follows it now (exp_seq above already
         * counts those EXPERIENCE records) */
        a->deferring = false;
        flush_later(a);
    }
}

/* ERROR (frozen): refusals outside a session, and frames that did not decode (msg_id 0). */
static void send_error(app_t *a, uint8_t msg_id, int code, uint32_t detail)
{
    (void)APP_OUT(a, MFLC_MSG_ERROR, error);
    a->out.u.error.msg_id = msg_id;
    a->out.u.error.code = (uint8_t)(code < 0 ? -code : code);
    a->out.u.error.detail = detail;
    app_send(a);
}

/* ACK: the reply of a request without another reply, or its refusal (remembered for a repeat). */
static void send_ack(app_t *a, uint16_t seq, uint8_t msg_id, int code, uint32_t detail)
{
    uint8_t c = (uint8_t)(code < 0 ? -code : code);
    if (c != MFLC_ERROR_OK && c != MFLC_ERROR_SEQUENCE) {
        app_refusal_t *r = &a->link.refused[a->link.refused_next];
        a->link.refused_next = (uint8_t)((a->link.refused_next + 1u) % APP_REFUSED_KEPT);
        r->seq = seq;
        r->msg_id = msg_id;
        r->code = c;
        r->detail = detail;
    }
    (void)APP_OUT(a, MFLC_MSG_ACK, ack);
    a->out.u.ack.seq = seq;
    a->out.u.ack.msg_id = msg_id;
    a->out.u.ack.code = c;
    a->out.u.ack.detail = detail;
    app_send(a);
}

void app_send_text(app_t *a, uint8_t severity, uint16_t code, const char *text)
{
    (void)APP_OUT(a, MFLC_MSG_TEXT, text);
    a->out.u.text.severity = severity;
    a->out.u.text.code = code;
    size_t n = bounded_strlen(text, sizeof a->out.u.text.text);
    memcpy(a->out.u.text.text, text, n);
    a->out.u.text.text_len = (uint16_t)n;
    app_send(a);
}

/* The port's start-up reports (why it last reset, clock warnings) as TEXT events: after boot and after every
 * HELLO, so a host that connects later still learns why the board last restarted. */
static void send_boot_reports(app_t *a)
{
    char text[sizeof a->out.u.text.text + 1u];
    uint8_t severity;
    uint16_t code;
    for (unsigned i = 0; port_boot_report(i, &severity, &code, text, sizeof text); i++) {
        app_send_text(a, severity, code, text);
    }
}

static void send_heartbeat(app_t *a, uint16_t seq)
{
    (void)APP_OUT(a, MFLC_MSG_HEARTBEAT, heartbeat);
    a->out.u.heartbeat.seq = seq;
    a->out.u.heartbeat.tick = a->tick;
    a->out.u.heartbeat.mode = failsafe_active(&a->fs) ? (uint8_t)MFLC_MODE_SAFE : a->mode;
    a->out.u.heartbeat.flags = (uint8_t)((failsafe_active(&a->fs) ? 1u : 0u) | ((a->fs.reasons & FAILSAFE_REASON_GUARD) ? 2u : 0u));
    app_send(a);
}

/* Core error (mflc_err.h) -> protocol error code (enum mflc_error). */
static int proto_code(int err)
{
    switch (err) {
    case MFLC_ERR_CRC: return MFLC_ERROR_CRC;
    case MFLC_ERR_DIMS: return MFLC_ERROR_DIMS;
    case MFLC_ERR_QFORMAT: return MFLC_ERROR_QFORMAT;
    case MFLC_ERR_HASH: return MFLC_ERROR_HASH;
    case MFLC_ERR_VERSION: return MFLC_ERROR_VERSION;
    case MFLC_ERR_RANGE: return MFLC_ERROR_RANGE;
    case MFLC_ERR_STATE: return MFLC_ERROR_STATE;
    case MFLC_ERR_NOSPACE: return MFLC_ERROR_NOSPACE;
    default: return MFLC_ERROR_ARG;
    }
}

/* ------------------------------------------------------------------------------------------ configuration */

pd_config_t app_pd_cfg(q16_t kp, q16_t kd, q16_t lim)
{
    pd_config_t c;
    memset(&c, 0, sizeof c);
    c.kp = kp;
    c.kd = kd;
    c.dt = Q16_RATIO(1, 100);
    c.out_min = -lim;
    c.out_max = lim;
    c.deriv = PD_DERIV_RATE;
    return c;
}

/* The designs built into this image (CMake MFLC_DESIGNS; all four unless the build says otherwise). */
#if !defined(MFLC_WITH_D1) && !defined(MFLC_WITH_D2_LEAN) && !defined(MFLC_WITH_D2_DRONE) && !defined(MFLC_WITH_D3)
#define MFLC_WITH_D1 1
#define MFLC_WITH_D2_LEAN 1
#define MFLC_WITH_D2_DRONE 1
#define MFLC_WITH_D3 1
#endif

const app_design_t *design_for(uint32_t design)
{
    switch (design) {
#ifdef MFLC_WITH_D1
    case MFLC_DESIGN_D1_SWINGUP: return &app_design_d1;
#endif
#ifdef MFLC_WITH_D2_LEAN
    case MFLC_DESIGN_D2_LEAN: return &app_design_d2_lean;
#endif
#ifdef MFLC_WITH_D2_DRONE
    case MFLC_DESIGN_D2_DRONE: return &app_design_d2_drone;
#endif
#ifdef MFLC_WITH_D3
    case MFLC_DESIGN_D3_ROBOT: return &app_design_d3;
#endif
    default: return NULL; /* unknown, or not built into this image: PARAM_SET design is refused */
    }
}

int app_table_init(app_t *a, unsigned id, uint8_t kind, uint32_t n_states, uint32_t n_actions, uint32_t disc_hash)
{
    if (id >= APP_MAX_TABLES || n_actions > 0xFFFFu) {
        return MFLC_ERR_ARG;
    }
    uint8_t frac_bits = (uint8_t)P(a, MFLC_PARAM_FRAC_BITS);
    if (id < a->n_tables_before && a->n_states[id] == n_states && a->n_actions[id] == n_actions &&
        a->disc_hash[id] == disc_hash && a->store[id].cfg.kind == kind && a->store[id].cfg.frac_bits == frac_bits) {
        /* same shape, Q-format and discretisation: the table keeps its content and version (a parameter that
         * does not change it, or a resume that sets every parameter again, leaves the host's table in place) */
        if (a->n_tables < id + 1u) {
            a->n_tables = (uint8_t)(id + 1u);
        }
        return MFLC_OK;
    }
    qtable_config_t qc;
    memset(&qc, 0, sizeof qc);
    qc.table_id = (uint16_t)id;
    qc.kind = kind;
    qc.frac_bits = frac_bits;
    qc.n_states = n_states;
    qc.n_actions = (uint16_t)n_actions;
    qc.initial_value = 0;
    qc.disc_hash = disc_hash;
    qc.slot[0] = slot_ptr(id, 0);
    qc.slot[1] = slot_ptr(id, 1);
    qc.slot_bytes = APP_SLOT_BYTES;
    int rc = qtable_init(a->checking ? NULL : &a->store[id], &qc);
    if (rc < 0 || a->checking) {
        return rc;
    }
    a->n_states[id] = n_states;
    a->n_actions[id] = n_actions;
    a->disc_hash[id] = disc_hash;
    if (a->n_tables < id + 1u) {
        a->n_tables = (uint8_t)(id + 1u);
    }
    a->table_error[id] = 0;
    return MFLC_OK;
}

void app_send_experience(app_t *a, uint8_t table, uint32_t state, uint16_t action, uint32_t next_state,
                         uint16_t next_action, uint8_t events, const int16_t *raw, uint16_t n)
{
    if (P(a, MFLC_PARAM_EXPERIENCE) == 0) {
        return;
    }
    mflc_experience_t *e = APP_OUT(a, MFLC_MSG_EXPERIENCE, experience);
    e->seq = a->link.exp_seq;
    e->tick = a->tick;
    e->table_id = table;
    e->state = state;
    e->action = action;
    e->next_state = next_state;
    e->next_action = next_action;
    e->events = events;
    if (n > sizeof e->raw / sizeof e->raw[0]) {
        n = (uint16_t)(sizeof e->raw / sizeof e->raw[0]);
    }
    memcpy(e->raw, raw, (size_t)n * sizeof raw[0]);
    e->raw_len = n;
    /* kept in the ring for EXP_REQUEST; sequenced so the host sees a gap and applies each record once */
    a->link.exp_ring[a->link.exp_seq % APP_EXP_RING] = *e;
    a->link.exp_seq++;
    if (a->link.exp_kept < APP_EXP_RING) {
        a->link.exp_kept++;
    }
    app_send(a);
}

void app_send_act_cart(app_t *a, uint16_t tick, q16_t volts, uint8_t section, uint8_t flags)
{
    (void)APP_OUT(a, MFLC_MSG_ACT_CART, act_cart);
    a->out.u.act_cart.tick = tick;
    a->out.u.act_cart.volts = app_to_raw16(volts, 100);
    a->out.u.act_cart.section = section;
    a->out.u.act_cart.flags = flags;
    app_send_act(a);
}

uint32_t app_select(app_t *a, unsigned table, uint32_t state, uint32_t n_actions)
{
    uint32_t act = 0;
    const int16_t *row = table < a->n_tables ? qtable_row(&a->store[table], state) : NULL;
    if (row == NULL || policy_step(&a->policy, row, n_actions, &act) < 0) {
        act = n_actions / 2u;
    }
    return act;
}

q16_t app_safe_output(app_t *a, q16_t u, q16_t x, q16_t v, bool running, uint8_t *flags)
{
    bool safe = failsafe_active(&a->fs);
    u = failsafe_output(&a->fs, u, x, v);
    if (!running && !safe) {
        u = 0;
    }
    u = failsafe_saturate(&a->fs, u);
    if (safe) {
        *flags |= MFLC_ACT_CART_FLAGS_FAILSAFE;
    }
    if (a->fs.reasons & FAILSAFE_REASON_GUARD) {
        *flags |= MFLC_ACT_CART_FLAGS_GUARD;
    }
    return u;
}

/* Builds the recognition function, the tables and the controllers from the parameters. */
static int configure(app_t *a)
{
    q16_t vlim = P(a, MFLC_PARAM_V_LIMIT);
    /* the design (re)builds its tables; app_table_init keeps those whose shape did not change, and a configuration
     * is checked whole before any table is rebuilt (below). After a failed configure (a refused parameter's
     * rollback) the count is the last good one's, so the rollback keeps every table (found by
     * tests/fuzz/fuzz_app.c twice: a refused d1_dx_min put back the built-in table, version 0, under the host's
     * learned one; a refused switch from D2 lean to D1 had rebuilt table 0 for D1 before D1's controller refused
     * the configuration) */
    if (a->configured) {
        a->n_tables_before = a->n_tables;
    }
    a->configured = false;
    if (!a->keep_tables) {
        a->n_tables = 0;
    }
    /* a controller-parameter change keeps the running policy (kind, PRNG state) and failsafe state */
    policy_t old_policy = a->policy;
    failsafe_t old_fs = a->fs;

    failsafe_config_t fc;
    memset(&fc, 0, sizeof fc);
    fc.timeout_ticks = (uint32_t)P(a, MFLC_PARAM_FAILSAFE_TICKS);
    fc.mode = (uint8_t)P(a, MFLC_PARAM_FAILSAFE_MODE);
    fc.safe_value = 0;
    fc.hold_pd = app_pd_cfg(P(a, MFLC_PARAM_D1_INIT_KP), P(a, MFLC_PARAM_D1_INIT_KD), vlim);
    fc.out_min = -vlim;
    fc.out_max = vlim;
    fc.x_min = P(a, MFLC_PARAM_TRACK_MIN);
    fc.x_max = P(a, MFLC_PARAM_TRACK_MAX);
    fc.theta_limit = 0;
    int rc = failsafe_init(&a->fs, &fc);
    if (rc < 0) {
        return rc;
    }

    policy_config_t pc;
    memset(&pc, 0, sizeof pc);
    pc.kind = POLICY_GREEDY;
    pc.roulette_floor = P(a, MFLC_PARAM_ROULETTE_FLOOR);
    pc.seed = 1;
    pc.stream = 54;
    rc = policy_init(&a->policy, &pc);
    if (rc < 0) {
        return rc;
    }
    if (a->keep_tables) {
        old_policy.cfg.roulette_floor = pc.roulette_floor;
        a->policy = old_policy;
        failsafe_config_t cfg = a->fs.cfg;
        pd_t hold = a->fs.hold;
        a->fs = old_fs;
        a->fs.cfg = cfg;
        a->fs.hold.cfg = hold.cfg;
    }

    uint32_t design = (uint32_t)P(a, MFLC_PARAM_DESIGN);
    a->design = design_for(design);
    if (a->design == NULL) {
        return MFLC_ERR_ARG;
    }
    if (!a->keep_tables) {
        /* the designs share one union: a design switched in must not read the previous one's state as its own
         * (found by tests/fuzz/fuzz_app.c: D2 lean read D1's bytes as a bool); IDLE restarts it anyway */
        memset(&a->u, 0, sizeof a->u);
    }
    /* twice: first checking the whole configuration with no table built, then for real (a design's configure is
     * idempotent), so a configuration refused by its last step has not rebuilt a table on the way */
    uint8_t n = a->n_tables;
    a->checking = true;
    rc = a->design->configure(a);
    a->checking = false;
    a->n_tables = n;
    if (rc < 0 || (rc = a->design->configure(a)) < 0) {
        return rc;
    }
    a->configured = true;
    return MFLC_OK;
}

/* Re-reads the controller parameters without touching the tables (gains may change between episodes). */
static int reconfigure_controllers(app_t *a)
{
    a->keep_tables = true;
    uint8_t n = a->n_tables;
    int rc = configure(a);
    a->n_tables = n;
    a->keep_tables = false;
    return rc;
}

void app_init(app_t *a)
{
    memset(a, 0, sizeof *a);
    mflc_deframer_init(&a->rx);
    for (unsigned i = 0; i < MFLC_PARAM_COUNT; i++) {
        a->params[i] = mflc_params[i].def;
    }
    a->mode = MFLC_MODE_IDLE;
    (void)configure(a);
}

/* Failsafe events as TEXT (and, when it engages, an unsolicited HEARTBEAT with the flag). */
static void report_failsafe(app_t *a)
{
    uint8_t ev = failsafe_take_events(&a->fs);
    if (ev & FAILSAFE_EVT_ENTERED) {
        a->failsafes++;
        app_send_text(a, MFLC_SEVERITY_WARNING, APP_EVT_FAILSAFE_ENTERED,
                      (a->fs.reasons & FAILSAFE_REASON_SILENT) ? "failsafe engaged: link silent (firmware clock)"
                      : (a->fs.reasons & FAILSAFE_REASON_LINK) ? "failsafe engaged: host link silent"
                                                                : "failsafe engaged: constraint guard");
        send_heartbeat(a, 0);
    }
    if (ev & FAILSAFE_EVT_RELEASED) {
        app_send_text(a, MFLC_SEVERITY_NOTICE, APP_EVT_FAILSAFE_RELEASED, "failsafe released: host link back");
    }
    if (ev & FAILSAFE_EVT_GUARD) {
        app_send_text(a, MFLC_SEVERITY_CRITICAL, APP_EVT_GUARD, "constraint guard: track limit");
    }
}

/* Everything that happens after a tick: failsafe events and telemetry. */
static void after_tick(app_t *a)
{
    if (a->fs.events) {
        report_failsafe(a);
    }
    uint32_t tt = (uint32_t)P(a, MFLC_PARAM_TELEMETRY_TICKS);
    if (tt != 0u && a->tick % tt == 0u) {
        qtable_identity_t id;
        qtable_identity(&a->store[0], &id);
        mflc_telemetry_t *t = APP_OUT(a, MFLC_MSG_TELEMETRY, telemetry);
        t->tick = a->tick;
        t->episode = a->episode;
        t->mode = failsafe_active(&a->fs) ? (uint8_t)MFLC_MODE_SAFE : a->mode;
        t->section = a->section;
        t->table_version = id.version;
        t->table_crc32 = id.crc32;
        t->overruns = (uint16_t)failsafe_overruns(&a->fs);
        t->failsafes = (uint16_t)a->failsafes;
        t->rx_errors = (uint16_t)(CAN_ON(a) ? a->can.rx.errors : a->rx.errors);
        t->decisions = a->decisions;
        uint32_t overruns, framing;
        port_link_errors(&overruns, &framing);
        t->link_overruns = (uint16_t)(overruns > 0xFFFFu ? 0xFFFFu : overruns);
        t->link_framing = (uint16_t)(framing > 0xFFFFu ? 0xFFFFu : framing);
        t->reset_cause = port_reset_cause();
        if (CAN_ON(a)) {
            port_can_status_t cs;
            port_can_status(&cs);
            t->can_state = cs.state;
            t->can_tec = cs.tec;
            t->can_rec = cs.rec;
            t->can_bus_offs = (uint16_t)(cs.bus_offs > 0xFFFFu ? 0xFFFFu : cs.bus_offs);
            t->can_lost = (uint16_t)(cs.lost > 0xFFFFu ? 0xFFFFu : cs.lost);
        }
        app_send(a);
    }
}

/* The tick boundary: single-entry updates and a completed table that arrived since the previous tick take
 * effect now, before this tick's control (in lockstep: everything the host sent before the sensor frame). */
static void tick_boundary(app_t *a)
{
    for (unsigned t = 0; t < a->n_tables; t++) {
        qtable_store_t *st = &a->store[t];
        if (st->q_count == 0u && st->rx != QTABLE_RX_READY) {
            continue; /* the common tick: nothing to apply */
        }
        uint32_t errs = st->update_errors;
        if (qtable_tick_boundary(st)) {
            app_send_text(a, MFLC_SEVERITY_INFO, APP_EVT_TABLE_SWAPPED, "table swapped");
        }
        if (st->update_errors != errs) {
            app_send_text(a, MFLC_SEVERITY_ERROR, APP_EVT_UPDATE_LOST, "Q update lost: table full");
        }
    }
}

static void run_tick(app_t *a)
{
    tick_boundary(a);
    a->tick++;
    failsafe_tick(&a->fs);
    if (a->guard_release) {
        a->guard_release = false;
        q16_t x = 0, th = 0;
        if (a->sensor.id == MFLC_MSG_HIL_CART) {
            x = app_from_raw(a->sensor.u.hil_cart.x, 10000);
            th = app_from_raw(a->sensor.u.hil_cart.theta, 10000);
        }
        if (failsafe_clear_guard(&a->fs, x, th) < 0) {
            app_send_text(a, MFLC_SEVERITY_CRITICAL, APP_EVT_GUARD, "guard kept: rig beyond limits");
        }
    }
    bool running = a->configured && (a->mode == MFLC_MODE_LOCKSTEP || a->mode == MFLC_MODE_FREE_RUN);
    if (a->design != NULL) {
        /* free-running (real time): the actuator frame leaves first, the tick's records and events after it.
         * Lockstep keeps them before it: there the actuator frame tells the host that the tick's records are
         * all in (PROTOCOL.md), and the plant waits anyway. */
        a->deferring = a->mode == MFLC_MODE_FREE_RUN;
        a->later_len = 0;
        a->design->tick(a, running);
        a->deferring = false;
        flush_later(a);
    }
    after_tick(a);
}

/* noinline: with LTO it would vanish into the main loop, and bench/insn_per_tick.py subtracts it by symbol */
__attribute__((noinline)) void app_timer_tick(app_t *a)
{
    if (a->mode == MFLC_MODE_LOCKSTEP) {
        /* lockstep: only sensor frames tick, so a silent host would never be noticed by the tick count; the
         * firmware's own clock bounds the silence (failsafe.h: clock bound) */
        failsafe_clock(&a->fs);
        if (a->fs.events) {
            report_failsafe(a);
        }
        return;
    }
    /* free-running: ticks come from the port's timer and use the latest sensor frame */
    if (a->mode != MFLC_MODE_FREE_RUN || a->design == NULL) {
        return;
    }
    if (!a->have_sensors) {
        memset(&a->sensor, 0, sizeof a->sensor);
        a->sensor.id = a->design->sensor_msg;
    }
    run_tick(a);
}

/* ------------------------------------------------------------------------------------------ tables */

/* TABLE_STATUS answering request `seq`: pending Q updates are applied first, so active_crc32 is the CRC of the
 * table the next tick uses (unless a staged one swaps in at that boundary: state READY). */
static void send_table_status(app_t *a, uint8_t table, uint16_t seq)
{
    if (table >= a->n_tables) {
        send_ack(a, seq, MFLC_MSG_TABLE_QUERY, MFLC_ERROR_ARG, table);
        return;
    }
    qtable_store_t *st = &a->store[table];
    uint32_t errs = st->update_errors;
    qtable_apply_pending(st);
    if (st->update_errors != errs) {
        app_send_text(a, MFLC_SEVERITY_ERROR, APP_EVT_UPDATE_LOST, "Q update lost: table full");
    }
    qtable_identity_t id;
    qtable_identity(st, &id);
    uint32_t content = qtable_content_crc(st);
    mflc_table_status_t *t = APP_OUT(a, MFLC_MSG_TABLE_STATUS, table_status);
    t->table_id = table;
    t->seq = seq;
    t->active_version = id.version;
    t->active_crc32 = content;
    t->updates = id.updates;
    t->update_errors = (uint16_t)(st->update_errors > 0xFFFFu ? 0xFFFFu : st->update_errors);
    t->error = a->table_error[table];
    uint8_t rx = qtable_rx_state(st);
    if (rx == QTABLE_RX_RECEIVING) {
        t->state = MFLC_TABLE_STATE_RECEIVING;
        uint8_t bm[(QTABLE_MAX_GRANULES + 7u) / 8u];
        uint32_t n_gran = 0, n_missing = 0;
        if (qtable_missing(st, bm, sizeof bm, &n_gran, &n_missing) == 0) {
            uint32_t first = 0;
            while (first < n_gran && !(bm[first / 8u] & (1u << (first % 8u)))) {
                first++;
            }
            t->missing = (uint16_t)n_missing;
            t->first_missing = (uint16_t)first;
            uint32_t got = (n_gran - n_missing) * QTABLE_GRANULE_BYTES;
            t->received = got > st->rx_bytes ? st->rx_bytes : got;
            uint16_t nb = 0;
            for (uint32_t g = first; g < n_gran && nb < sizeof t->bitmap * 8u; g++, nb++) {
                if (bm[g / 8u] & (1u << (g % 8u))) {
                    t->bitmap[nb / 8u] |= (uint8_t)(1u << (nb % 8u));
                }
            }
            t->bitmap_len = (uint16_t)((nb + 7u) / 8u);
        }
    } else if (rx == QTABLE_RX_READY) {
        t->state = MFLC_TABLE_STATE_READY;
    } else {
        t->state = a->table_error[table] ? (uint8_t)MFLC_TABLE_STATE_REJECTED
                                         : (id.version ? (uint8_t)MFLC_TABLE_STATE_ACTIVE : (uint8_t)MFLC_TABLE_STATE_EMPTY);
    }
    app_send(a);
}

static void on_table_begin(app_t *a, const mflc_table_begin_t *b)
{
    if (b->table_id >= a->n_tables) {
        send_ack(a, b->seq, MFLC_MSG_TABLE_BEGIN, MFLC_ERROR_ARG, b->table_id);
        return;
    }
    qtable_desc_t d;
    memset(&d, 0, sizeof d);
    d.table_id = b->table_id;
    d.kind = b->kind;
    d.frac_bits = b->frac_bits;
    d.n_states = b->n_states;
    d.n_actions = b->n_actions;
    d.default_value = b->default_value;
    d.n_records = b->n_records;
    d.disc_hash = b->disc_hash;
    d.version = b->version;
    d.crc32 = b->crc32;
    int rc = qtable_begin(&a->store[b->table_id], &d);
    if (rc == 0) {
        /* the declared size must be what the descriptor implies */
        uint32_t want = b->kind == QTABLE_KIND_DENSE ? 2u * b->n_states * b->n_actions
                                                      : b->n_records * qtable_sparse_stride(b->n_states, b->n_actions);
        if (want != b->size) {
            qtable_abort(&a->store[b->table_id]);
            rc = MFLC_ERR_DIMS;
        }
    }
    if (rc < 0) {
        a->table_error[b->table_id] = (uint8_t)proto_code(rc);
        uint32_t detail = rc == MFLC_ERR_HASH ? a->disc_hash[b->table_id]
                          : rc == MFLC_ERR_DIMS ? (a->n_states[b->table_id] << 8) | a->n_actions[b->table_id]
                          : rc == MFLC_ERR_VERSION ? a->store[b->table_id].desc[a->store[b->table_id].active].version
                                                   : 0u;
        send_ack(a, b->seq, MFLC_MSG_TABLE_BEGIN, proto_code(rc), detail);
        return;
    }
    a->table_error[b->table_id] = 0;
    a->link.begin_seq[b->table_id] = b->seq;
    send_table_status(a, b->table_id, b->seq);
}

/* TABLE_CHUNK: not a request of its own (idempotent, any order, the receive bitmap tracks it); its seq names the
 * TABLE_BEGIN of its transfer, so a late copy from an earlier transfer is ignored. Success is silent. */
static void on_table_chunk(app_t *a, const mflc_table_chunk_t *c)
{
    if (c->table_id >= a->n_tables) {
        send_ack(a, c->seq, MFLC_MSG_TABLE_CHUNK, MFLC_ERROR_ARG, c->table_id);
        return;
    }
    if (qtable_rx_state(&a->store[c->table_id]) != QTABLE_RX_RECEIVING || c->seq != a->link.begin_seq[c->table_id]) {
        a->link.stale++; /* committed, aborted or another transfer: a late copy */
        return;
    }
    int rc = qtable_write_chunk(&a->store[c->table_id], c->offset, c->data, c->data_len);
    if (rc < 0) {
        send_ack(a, c->seq, MFLC_MSG_TABLE_CHUNK, proto_code(rc), c->offset);
    }
}

static void on_table_commit(app_t *a, const mflc_table_commit_t *c)
{
    if (c->table_id >= a->n_tables) {
        send_ack(a, c->seq, MFLC_MSG_TABLE_COMMIT, MFLC_ERROR_ARG, c->table_id);
        return;
    }
    qtable_store_t *st = &a->store[c->table_id];
    int rc;
    if (qtable_rx_state(st) != QTABLE_RX_RECEIVING) {
        rc = MFLC_ERR_STATE;
    } else {
        uint32_t n_missing = 0;
        uint8_t bm[(QTABLE_MAX_GRANULES + 7u) / 8u];
        rc = qtable_missing(st, bm, sizeof bm, NULL, &n_missing);
        if (rc == 0 && n_missing) {
            send_ack(a, c->seq, MFLC_MSG_TABLE_COMMIT, MFLC_ERROR_INCOMPLETE, n_missing);
            return;
        }
        rc = qtable_commit(st);
    }
    if (rc < 0) {
        a->table_error[c->table_id] = (uint8_t)proto_code(rc);
        send_ack(a, c->seq, MFLC_MSG_TABLE_COMMIT, proto_code(rc), 0);
        return;
    }
    send_table_status(a, c->table_id, c->seq);
}

static void on_table_read(app_t *a, const mflc_table_read_t *r)
{
    if (r->table_id >= a->n_tables || r->length > MFLC_TABLE_CHUNK_SIZE) {
        send_ack(a, r->seq, MFLC_MSG_TABLE_READ, MFLC_ERROR_ARG, r->table_id);
        return;
    }
    qtable_store_t *st = &a->store[r->table_id];
    qtable_apply_pending(st);
    const qtable_desc_t *d = &st->desc[st->active];
    uint32_t size = d->kind == QTABLE_KIND_DENSE ? 2u * d->n_states * d->n_actions
                                                 : d->n_records * qtable_sparse_stride(d->n_states, d->n_actions);
    if (r->offset > size || r->length > size - r->offset) {
        send_ack(a, r->seq, MFLC_MSG_TABLE_READ, MFLC_ERROR_RANGE, size);
        return;
    }
    (void)APP_OUT(a, MFLC_MSG_TABLE_CHUNK, table_chunk);
    a->out.u.table_chunk.table_id = r->table_id;
    a->out.u.table_chunk.offset = r->offset;
    a->out.u.table_chunk.seq = r->seq;
    memcpy(a->out.u.table_chunk.data, (const uint8_t *)st->cfg.slot[st->active] + r->offset, r->length);
    a->out.u.table_chunk.data_len = r->length;
    app_send(a);
}

/* EXP_REQUEST: the records from `from` on, again, then ACK(OK, next seq); ACK(RANGE, oldest kept) if gone. */
static void on_exp_request(app_t *a, uint16_t from, uint16_t seq)
{
    app_link_t *l = &a->link;
    uint16_t n = (uint16_t)(l->exp_seq - from);
    if (n > l->exp_kept) {
        send_ack(a, seq, MFLC_MSG_EXP_REQUEST, MFLC_ERROR_RANGE, (uint16_t)(l->exp_seq - l->exp_kept));
        return;
    }
    for (uint16_t k = 0; k < n; k++) {
        (void)APP_OUT(a, MFLC_MSG_EXPERIENCE, experience);
        a->out.u.experience = l->exp_ring[(uint16_t)(from + k) % APP_EXP_RING];
        app_send(a);
    }
    send_ack(a, seq, MFLC_MSG_EXP_REQUEST, MFLC_ERROR_OK, l->exp_seq);
}

/* ------------------------------------------------------------------------------------------ parameters */

static void send_param(app_t *a, int i, uint16_t seq)
{
    (void)APP_OUT(a, MFLC_MSG_PARAM_VALUE, param_value);
    a->out.u.param_value.seq = seq;
    a->out.u.param_value.param_id = mflc_params[i].id;
    a->out.u.param_value.type = mflc_params[i].type;
    a->out.u.param_value.value = a->params[i];
    a->out.u.param_value.min = mflc_params[i].min;
    a->out.u.param_value.max = mflc_params[i].max;
    app_send(a);
}

static void on_param_set(app_t *a, const mflc_param_set_t *p)
{
    int i = param_index(p->param_id);
    if (i < 0) {
        send_ack(a, p->seq, MFLC_MSG_PARAM_SET, MFLC_ERROR_PARAM, p->param_id);
        return;
    }
    const mflc_param_info_t *info = &mflc_params[i];
    if (p->value < info->min || p->value > info->max) {
        send_ack(a, p->seq, MFLC_MSG_PARAM_SET, MFLC_ERROR_RANGE, p->param_id);
        return;
    }
    if (p->value == a->params[i]) {
        send_param(a, i, p->seq); /* the value it has: nothing changes (configuration is idempotent) */
        return;
    }
    if (info->idle_only && a->mode != MFLC_MODE_IDLE) {
        send_ack(a, p->seq, MFLC_MSG_PARAM_SET, MFLC_ERROR_STATE, p->param_id);
        return;
    }
    int32_t old = a->params[i];
    a->params[i] = p->value;
    int rc = info->idle_only ? configure(a) : reconfigure_controllers(a);
    if (rc < 0) {
        a->params[i] = old;
        (void)(info->idle_only ? configure(a) : reconfigure_controllers(a));
        send_ack(a, p->seq, MFLC_MSG_PARAM_SET, MFLC_ERROR_RANGE, p->param_id);
        return;
    }
    send_param(a, i, p->seq);
}

/* ------------------------------------------------------------------------------------------ modes */

static void on_mode(app_t *a, const mflc_mode_t *m)
{
    if (m->mode > MFLC_MODE_FREE_RUN || m->policy > MFLC_POLICY_ROULETTE) {
        send_ack(a, m->seq, MFLC_MSG_MODE, MFLC_ERROR_RANGE, m->mode);
        return;
    }
    if (!a->configured) {
        send_ack(a, m->seq, MFLC_MSG_MODE, MFLC_ERROR_STATE, 0);
        return;
    }
    if (policy_set_kind(&a->policy, m->policy) < 0) {
        send_ack(a, m->seq, MFLC_MSG_MODE, MFLC_ERROR_RANGE, m->policy);
        return;
    }
    /* epsilon on the wire: 65535 = 1; the core takes probability * 65536 */
    a->policy.cfg.epsilon_q16 = m->epsilon == 0xFFFFu ? 65536u : m->epsilon;
    if (m->seed != 0u) {
        pcg32_seed(&a->policy.rng, m->seed, 54u);
    }
    if (a->mode == MFLC_MODE_IDLE && m->mode != MFLC_MODE_IDLE) {
        a->design->reset(a);
    }
    a->mode = m->mode;
    send_heartbeat(a, m->seq);
}

static void on_episode(app_t *a, const mflc_episode_t *e)
{
    if (e->command < 1u || e->command > 3u || a->design == NULL) {
        send_ack(a, e->seq, MFLC_MSG_EPISODE, MFLC_ERROR_RANGE, e->command);
        return;
    }
    a->episode = e->episode;
    a->episode_target[0] = e->target[0];
    a->episode_target[1] = e->target[1];
    if (e->command == 1u) {
        /* a new episode: the operator (or the simulator) put the rig back, so a latched constraint guard is
         * released at the next tick if that tick's sensor frame is inside the limits again */
        a->guard_release = (a->fs.reasons & FAILSAFE_REASON_GUARD) != 0u;
        a->design->reset(a);
    } else {
        /* the host ends the episode, or saw a constraint it alone can detect (the pendulum tip) */
        a->design->end(a, e->command == 3u ? APP_EV_TIP : 0u);
    }
    send_heartbeat(a, e->seq);
}

/* ------------------------------------------------------------------------------------------ the link */

/* HELLO: a new nonce opens a new session (sequence ids and the experience ring start again); the same nonce
 * again (a repeated HELLO) is answered without touching the session. */
static void on_hello(app_t *a, bool v1_framing)
{
    const mflc_hello_t *h = &a->in.u.hello;
    bool match = !v1_framing && h->protocol_version == MFLC_PROTOCOL_VERSION && h->schema_hash == MFLC_SCHEMA_HASH;
    uint32_t nonce = h->nonce;
    if (!match) {
        (void)APP_OUT(a, MFLC_MSG_ERROR, error);
        a->out.u.error.msg_id = MFLC_MSG_HELLO;
        a->out.u.error.code = MFLC_ERROR_VERSION;
        a->out.u.error.detail = MFLC_SCHEMA_HASH;
        v1_framing ? send_v1(a) : app_send(a);
    }
    if (v1_framing) {
        /* a peer of protocol v1: it reads only the frozen messages in v1 framing; our session is untouched */
    } else if (!match) {
        a->paired = false;
    } else if (!a->paired || nonce != a->link.nonce) {
        app_link_t *l = &a->link;
        memset(l, 0, sizeof *l);
        l->nonce = nonce;
        a->paired = true;
    }
    mflc_hello_ack_t *k = APP_OUT(a, MFLC_MSG_HELLO_ACK, hello_ack);
    k->protocol_version = MFLC_PROTOCOL_VERSION;
    k->schema_hash = MFLC_SCHEMA_HASH;
    k->nonce = nonce;
    k->build_id = MFLC_BUILD_ID;
    k->board = port_board();
    k->design = (uint8_t)P(a, MFLC_PARAM_DESIGN);
    k->max_tables = APP_MAX_TABLES;
    k->table_capacity = APP_SLOT_BYTES;
    k->max_payload = MFLC_MAX_PAYLOAD;
    v1_framing ? send_v1(a) : app_send(a);
    if (!v1_framing) {
        failsafe_link_alive(&a->fs);
    }
    if (match) {
        send_boot_reports(a);
    }
}

/* The sequence id after s: ids wrap and skip 0 (0 is "not a reply" in the firmware's messages). */
static uint16_t seq_after(uint16_t s)
{
    return s == 0xFFFFu ? 1u : (uint16_t)(s + 1u);
}

/* A frame that arrives after a gap in the sequence: ACK(SEQUENCE, expected) once per round of the host's
 * resending (a frame with a seq not above the one that got the last refusal starts a new round). */
static void refuse_gap(app_t *a, uint16_t seq, uint8_t msg_id)
{
    app_link_t *l = &a->link;
    l->gaps++;
    if (l->nak_valid && (int16_t)(seq - l->nak_trigger) > 0) {
        return;
    }
    l->nak_valid = true;
    l->nak_trigger = seq;
    send_ack(a, seq, msg_id, MFLC_ERROR_SEQUENCE, seq_after(l->rx_seq));
}

/* The tick of a HIL sensor frame (its first field, on every sensor message). */
static uint16_t sensor_tick(const mflc_msg_t *m)
{
    return m->id == MFLC_MSG_HIL_CART ? m->u.hil_cart.tick
           : m->id == MFLC_MSG_HIL_DRONE ? m->u.hil_drone.tick : m->u.hil_robot.tick;
}

/* A HIL sensor frame: it runs after every request before it (its seq is the last one's); in lockstep the
 * frame of the tick just run is answered again from the kept actuator frame, never run twice. */
static void on_sensor(app_t *a)
{
    mflc_msg_t *m = &a->in;
    app_link_t *l = &a->link;
    uint16_t seq = (uint16_t)mflc_msg_seq(m);
    uint16_t d = (uint16_t)(seq - l->rx_seq);
    if (d != 0u) {
        if (d < 0x8000u) {
            refuse_gap(a, seq, m->id); /* a request before it is missing: the host sends again from there */
        } else {
            l->stale++; /* from before a request that was executed since: a late copy */
        }
        return;
    }
    if (a->design == NULL || m->id != a->design->sensor_msg) {
        send_ack(a, seq, m->id, MFLC_ERROR_STATE, a->design ? a->design->sensor_msg : 0u);
        return;
    }
    uint16_t tick = sensor_tick(m);
    bool same_epoch = l->tick_valid && l->last_tick_seq == seq;
    if (a->mode == MFLC_MODE_FREE_RUN) {
        if (a->have_sensors && same_epoch && (int16_t)(tick - l->last_tick) <= 0) {
            l->stale++; /* never replace the latest frame by an older one */
            return;
        }
    } else if (same_epoch && tick == l->last_tick) {
        l->repeated_ticks++;
        send_kept_act(a);
        return;
    } else if (same_epoch && (int16_t)(tick - l->last_tick) < 0) {
        l->stale++;
        return;
    }
    /* the id and the one member: the union is large, the sensor members are 10-22 bytes */
    a->sensor.id = m->id;
    if (m->id == MFLC_MSG_HIL_CART) {
        a->sensor.u.hil_cart = m->u.hil_cart;
    } else if (m->id == MFLC_MSG_HIL_DRONE) {
        a->sensor.u.hil_drone = m->u.hil_drone;
    } else {
        a->sensor.u.hil_robot = m->u.hil_robot;
    }
    a->have_sensors = true;
    l->tick_valid = true;
    l->last_tick = tick;
    l->last_tick_seq = seq;
    if (a->mode != MFLC_MODE_FREE_RUN) {
        run_tick(a); /* lockstep: exactly one tick per sensor frame (IDLE answers with a safe output) */
    }
}

/* A request executed for the first time (its seq is the next one). */
static void dispatch(app_t *a, const mflc_msg_t *m)
{
    switch (m->id) {
    case MFLC_MSG_HEARTBEAT: send_heartbeat(a, m->u.heartbeat.seq); break;
    case MFLC_MSG_TABLE_BEGIN: on_table_begin(a, &m->u.table_begin); break;
    case MFLC_MSG_TABLE_COMMIT: on_table_commit(a, &m->u.table_commit); break;
    case MFLC_MSG_TABLE_QUERY: send_table_status(a, m->u.table_query.table_id, m->u.table_query.seq); break;
    case MFLC_MSG_TABLE_READ: on_table_read(a, &m->u.table_read); break;
    case MFLC_MSG_Q_UPDATE: {
        const mflc_q_update_t *q = &m->u.q_update;
        int rc = q->table_id < a->n_tables ? qtable_queue_update(&a->store[q->table_id], q->state, q->action, q->value)
                                           : MFLC_ERR_ARG;
        if (rc < 0) {
            send_ack(a, q->seq, MFLC_MSG_Q_UPDATE, proto_code(rc), q->state);
        }
        break;
    }
    case MFLC_MSG_PARAM_GET: {
        int i = param_index(m->u.param_get.param_id);
        if (i < 0) {
            send_ack(a, m->u.param_get.seq, MFLC_MSG_PARAM_GET, MFLC_ERROR_PARAM, m->u.param_get.param_id);
        } else {
            send_param(a, i, m->u.param_get.seq);
        }
        break;
    }
    case MFLC_MSG_PARAM_SET: on_param_set(a, &m->u.param_set); break;
    case MFLC_MSG_MODE: on_mode(a, &m->u.mode); break;
    case MFLC_MSG_EPISODE: on_episode(a, &m->u.episode); break;
    case MFLC_MSG_EXP_REQUEST: on_exp_request(a, m->u.exp_request.from_seq, m->u.exp_request.seq); break;
    default: break;
    }
}

/* A repeated request (its seq was executed already): the same answer, from the state it left, without doing
 * it again; a refusal is repeated as it was. A repeated Q_UPDATE stays silent. */
static void answer_again(app_t *a, const mflc_msg_t *m, uint16_t seq)
{
    a->link.duplicates++;
    if ((uint16_t)(a->link.rx_seq - seq) >= 64u) {
        return; /* far behind: a late copy of an old frame, the host is not waiting for it */
    }
    for (unsigned i = 0; i < APP_REFUSED_KEPT; i++) {
        const app_refusal_t *r = &a->link.refused[i];
        if (r->seq == seq && r->msg_id == m->id && r->code != 0u) {
            send_ack(a, seq, m->id, r->code, r->detail);
            return;
        }
    }
    switch (m->id) {
    case MFLC_MSG_HEARTBEAT:
    case MFLC_MSG_MODE:
    case MFLC_MSG_EPISODE: send_heartbeat(a, seq); break;
    case MFLC_MSG_PARAM_GET:
    case MFLC_MSG_PARAM_SET: {
        int i = param_index(m->id == MFLC_MSG_PARAM_GET ? m->u.param_get.param_id : m->u.param_set.param_id);
        if (i >= 0) {
            send_param(a, i, seq);
        }
        break;
    }
    case MFLC_MSG_TABLE_BEGIN: send_table_status(a, m->u.table_begin.table_id, seq); break;
    case MFLC_MSG_TABLE_QUERY: send_table_status(a, m->u.table_query.table_id, seq); break;
    case MFLC_MSG_TABLE_COMMIT: send_table_status(a, m->u.table_commit.table_id, seq); break;
    case MFLC_MSG_TABLE_READ: on_table_read(a, &m->u.table_read); break;
    case MFLC_MSG_EXP_REQUEST: on_exp_request(a, m->u.exp_request.from_seq, seq); break;
    default: break;
    }
}

static bool is_request(uint8_t id)
{
    switch (id) {
    case MFLC_MSG_HEARTBEAT:
    case MFLC_MSG_TABLE_BEGIN:
    case MFLC_MSG_TABLE_COMMIT:
    case MFLC_MSG_TABLE_QUERY:
    case MFLC_MSG_TABLE_READ:
    case MFLC_MSG_Q_UPDATE:
    case MFLC_MSG_PARAM_GET:
    case MFLC_MSG_PARAM_SET:
    case MFLC_MSG_MODE:
    case MFLC_MSG_EPISODE:
    case MFLC_MSG_EXP_REQUEST: return true;
    default: return false;
    }
}

static void handle(app_t *a)
{
    mflc_msg_t *m = &a->in;
    failsafe_frame_seen(&a->fs); /* any valid frame: the clock bound restarts */
    a->link.bad_notified = 0;
    if (a->rx.last_v1) {
        if (m->id == MFLC_MSG_HELLO) {
            on_hello(a, true);
        }
        return;
    }
    if (m->id == MFLC_MSG_HELLO) {
        on_hello(a, false);
        return;
    }
    if (!a->paired) {
        send_error(a, m->id, MFLC_ERROR_VERSION, MFLC_SCHEMA_HASH);
        return;
    }
    if (m->id == MFLC_MSG_HIL_CART || m->id == MFLC_MSG_HIL_DRONE || m->id == MFLC_MSG_HIL_ROBOT) {
        on_sensor(a);
        return;
    }
    if (m->id == MFLC_MSG_TABLE_CHUNK) {
        failsafe_link_alive(&a->fs);
        on_table_chunk(a, &m->u.table_chunk);
        return;
    }
    if (!is_request(m->id)) {
        send_error(a, m->id, MFLC_ERROR_UNKNOWN_MSG, 0);
        return;
    }
    failsafe_link_alive(&a->fs);
    uint16_t seq = (uint16_t)mflc_msg_seq(m);
    uint16_t d = (uint16_t)(seq - a->link.rx_seq);
    if (seq == seq_after(a->link.rx_seq)) {
        a->link.rx_seq = seq;
        a->link.nak_valid = false;
        dispatch(a, m);
    } else if (d == 0u || d >= 0x8000u) {
        answer_again(a, m, seq);
    } else {
        refuse_gap(a, seq, m->id);
    }
}

void app_feed(app_t *a, const uint8_t *bytes, size_t len)
{
    while (len > 0u) {
        int rc;
        size_t used = mflc_deframer_feed(&a->rx, bytes, len, &a->in, &rc);
        if (rc == 1) {
            handle(a);
        } else if (rc < 0 && a->paired && a->link.bad_notified < 4u) {
            /* tell the host at once that a frame was lost on the line, so it sends again without waiting for
             * its timeout (at most 4 notices until a good frame: garbage is not amplified) */
            a->link.bad_notified++;
            send_error(a, 0, rc, a->rx.errors);
        }
        bytes += used;
        len -= used;
    }
}

void app_use_can(app_t *a, uint8_t node)
{
    a->can.on = true;
    a->can.node = node;
    mflc_can_rx_init(&a->can.rx, node);
}

void app_feed_can(app_t *a, const mflc_can_frame_t *f)
{
    int rc = mflc_can_rx_push(&a->can.rx, f, port_millis(), &a->in);
    if (rc == 1) {
        handle(a);
    } else if (rc < 0 && a->paired && a->link.bad_notified < 4u) {
        /* as on serial: the host learns at once that a message was lost and sends again */
        a->link.bad_notified++;
        send_error(a, 0, rc, a->can.rx.errors);
    }
}

/* Up to 32 received CAN frames into the app; true if the port may hold more. */
static bool poll_can(app_t *a)
{
    port_can_frame_t pf;
    mflc_can_frame_t f;
    for (unsigned i = 0; i < 32u; i++) {
        if (!port_can_recv(&pf)) {
            return false;
        }
        f.id = pf.id;
        f.len = pf.len;
        f.ext = (pf.flags & PORT_CAN_EXT) != 0u;
        f.rtr = (pf.flags & PORT_CAN_RTR) != 0u;
        memcpy(f.data, pf.data, sizeof f.data);
        app_feed_can(a, &f);
    }
    return true;
}

/* noinline: the reset and stall reports name the main loop by this symbol (tests, bench/insn_per_tick.py) */
__attribute__((noinline)) void app_run(void)
{
    static app_t app;
    app_init(&app);
    if (MFLC_APP_CAN && port_link_kind() == PORT_LINK_CAN) {
        app_use_can(&app, port_can_node());
        send_boot_reports(&app);
        for (;;) {
            port_watchdog_feed(); /* the port resets the processor when this loop stops */
            bool more = poll_can(&app);
            if (port_tick_due()) {
                (void)mflc_can_rx_expire(&app.can.rx, port_millis(), APP_CAN_REASSEMBLY_MS);
                app_timer_tick(&app);
                if (port_tick_due()) {
                    failsafe_overrun(&app.fs);
                }
                continue;
            }
            if (!more) {
                port_idle();
            }
        }
    }
    /* a leading delimiter ends whatever the line held before boot */
    static const uint8_t zero = 0;
    port_link_write(&zero, 1);
    send_boot_reports(&app);
    for (;;) {
        port_watchdog_feed(); /* the port resets the processor when this loop stops */
        const uint8_t *bytes;
        size_t n = port_link_peek(&bytes);
        if (n) {
            /* in place: the port's receive buffer is decoded without a copy (a batch of at most 256 bytes, so
             * a flood of input still lets the tick below run) */
            if (n > 256u) {
                n = 256u;
            }
            app_feed(&app, bytes, n);
            port_link_consume(n);
        }
        if (port_tick_due()) {
            app_timer_tick(&app);
            if (port_tick_due()) {
                failsafe_overrun(&app.fs);
            }
            continue;
        }
        if (n) {
            continue; /* more may be waiting (the rest of a wrapped ring) */
        }
        port_idle();
    }
}
