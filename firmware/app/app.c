/* app.c - firmware application: handshake, parameters, table transfer, and the D1 control tick. */
#include "app.h"

#include <string.h>

#include "crc32.h"
#include "fixp.h"
#include "port.h"

#ifndef MFLC_BUILD_ID
#define MFLC_BUILD_ID 0u
#endif

_Static_assert(QTABLE_CHUNK_BYTES == MFLC_TABLE_CHUNK_SIZE, "store chunk size must equal the protocol's");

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

static int param_index(uint16_t id)
{
    for (unsigned i = 0; i < MFLC_PARAM_COUNT; i++) {
        if (mflc_params[i].id == id) {
            return (int)i;
        }
    }
    return -1;
}

static int32_t P(const app_t *a, uint16_t id)
{
    int i = param_index(id);
    return i < 0 ? 0 : a->params[i];
}

/* Raw HIL units -> Q16.16 SI: v * 65536 / div, rounded half away from zero, saturated. */
static q16_t from_raw(int32_t v, int32_t div)
{
    int64_t n = (int64_t)v * 65536;
    int64_t q = (n >= 0 ? n + div / 2 : n - div / 2) / div;
    return q16_sat32(q);
}

/* Q16.16 SI -> raw i16 units (v * mul / 65536), rounded and saturated to int16. */
static int16_t to_raw16(q16_t v, int32_t mul)
{
    int64_t n = (int64_t)v * mul;
    int64_t q = (n >= 0 ? n + 32768 : n - 32768) / 65536;
    return q16_sat16(q16_sat32(q));
}

/* ------------------------------------------------------------------------------------------ sending */

static void send(app_t *a)
{
    int n = mflc_frame_encode(&a->out, a->tx, sizeof a->tx);
    if (n > 0) {
        port_link_write(a->tx, (size_t)n);
    }
}

static void send_error(app_t *a, uint8_t msg_id, int code, uint32_t detail)
{
    memset(&a->out, 0, sizeof a->out);
    a->out.id = MFLC_MSG_ERROR;
    a->out.u.error.msg_id = msg_id;
    a->out.u.error.code = (uint8_t)(code < 0 ? -code : code);
    a->out.u.error.detail = detail;
    send(a);
}

static void send_text(app_t *a, uint8_t severity, uint16_t code, const char *text)
{
    memset(&a->out, 0, sizeof a->out);
    a->out.id = MFLC_MSG_TEXT;
    a->out.u.text.severity = severity;
    a->out.u.text.code = code;
    size_t n = bounded_strlen(text, sizeof a->out.u.text.text);
    memcpy(a->out.u.text.text, text, n);
    a->out.u.text.text_len = (uint16_t)n;
    send(a);
}

static void send_heartbeat(app_t *a)
{
    memset(&a->out, 0, sizeof a->out);
    a->out.id = MFLC_MSG_HEARTBEAT;
    a->out.u.heartbeat.tick = a->tick;
    a->out.u.heartbeat.mode = failsafe_active(&a->fs) ? (uint8_t)MFLC_MODE_SAFE : a->mode;
    a->out.u.heartbeat.flags = (uint8_t)((failsafe_active(&a->fs) ? 1u : 0u) | ((a->fs.reasons & FAILSAFE_REASON_GUARD) ? 2u : 0u));
    send(a);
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

static pd_config_t pd_cfg(q16_t kp, q16_t kd, q16_t lim)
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

/* Builds the recognition function, the tables and the controllers from the parameters. */
static int configure(app_t *a)
{
    q16_t vlim = P(a, MFLC_PARAM_V_LIMIT);
    a->configured = false;
    a->n_tables = 0;

    failsafe_config_t fc;
    memset(&fc, 0, sizeof fc);
    fc.timeout_ticks = (uint32_t)P(a, MFLC_PARAM_FAILSAFE_TICKS);
    fc.mode = (uint8_t)P(a, MFLC_PARAM_FAILSAFE_MODE);
    fc.safe_value = 0;
    fc.hold_pd = pd_cfg(P(a, MFLC_PARAM_D1_INIT_KP), P(a, MFLC_PARAM_D1_INIT_KD), vlim);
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

    uint32_t design = (uint32_t)P(a, MFLC_PARAM_DESIGN);
    if (design == MFLC_DESIGN_D1_SWINGUP) {
        a->axes[0] = (disc_axis_t){P(a, MFLC_PARAM_D1_X_MIN), P(a, MFLC_PARAM_D1_X_MAX), P(a, MFLC_PARAM_D1_X_STEP)};
        a->axes[1] = (disc_axis_t){P(a, MFLC_PARAM_D1_W_MIN), P(a, MFLC_PARAM_D1_W_MAX), P(a, MFLC_PARAM_D1_W_STEP)};
        a->axes[2] = (disc_axis_t){P(a, MFLC_PARAM_D1_DX_MIN), P(a, MFLC_PARAM_D1_DX_MAX), P(a, MFLC_PARAM_D1_DX_STEP)};
        if ((rc = disc_state_count(a->axes, 2, &a->n_states)) < 0 || (rc = disc_axis_bins(&a->axes[2], &a->n_actions)) < 0 ||
            (rc = disc_hash(a->axes, 2, &a->axes[2], 1, &a->disc_hash)) < 0) {
            return rc;
        }
        qtable_config_t qc;
        memset(&qc, 0, sizeof qc);
        qc.table_id = 0;
        qc.kind = QTABLE_KIND_DENSE;
        qc.frac_bits = (uint8_t)P(a, MFLC_PARAM_FRAC_BITS);
        qc.n_states = a->n_states;
        qc.n_actions = (uint16_t)a->n_actions;
        qc.initial_value = 0;
        qc.disc_hash = a->disc_hash;
        qc.slot[0] = slot_ptr(0, 0);
        qc.slot[1] = slot_ptr(0, 1);
        qc.slot_bytes = APP_SLOT_BYTES;
        if ((rc = qtable_init(&a->store[0], &qc)) < 0) {
            return rc;
        }
        a->n_tables = 1;

        d1_config_t dc;
        memset(&dc, 0, sizeof dc);
        dc.swing_pd = pd_cfg(P(a, MFLC_PARAM_D1_SWING_KP), P(a, MFLC_PARAM_D1_SWING_KD), vlim);
        dc.pole_pd = pd_cfg(P(a, MFLC_PARAM_D1_POLE_KP), P(a, MFLC_PARAM_D1_POLE_KD), vlim);
        dc.cart_pd = pd_cfg(P(a, MFLC_PARAM_D1_CART_KP), P(a, MFLC_PARAM_D1_CART_KD), vlim);
        dc.init_pd = pd_cfg(P(a, MFLC_PARAM_D1_INIT_KP), P(a, MFLC_PARAM_D1_INIT_KD), vlim);
        dc.init_damp = P(a, MFLC_PARAM_D1_INIT_DAMP);
        dc.capture_angle = P(a, MFLC_PARAM_D1_CAPTURE);
        dc.release_angle = P(a, MFLC_PARAM_D1_RELEASE);
        dc.inverted_hold_ticks = (uint32_t)P(a, MFLC_PARAM_D1_HOLD_TICKS);
        dc.max_renewals = (uint32_t)P(a, MFLC_PARAM_D1_MAX_RENEWALS);
        dc.x_home = 0;
        dc.home_tol = P(a, MFLC_PARAM_D1_HOME_TOL);
        dc.home_v_tol = P(a, MFLC_PARAM_D1_HOME_V_TOL);
        dc.home_omega_tol = P(a, MFLC_PARAM_D1_HOME_W_TOL);
        dc.renew = (uint8_t)P(a, MFLC_PARAM_D1_RENEW);
        dc.reach_tol = P(a, MFLC_PARAM_D1_REACH_TOL);
        dc.max_ticks = (uint32_t)P(a, MFLC_PARAM_D1_MAX_TICKS);
        dc.v_min = -vlim;
        dc.v_max = vlim;
        if ((rc = d1_init(&a->d1, &dc)) < 0) {
            return rc;
        }
    } else {
        return MFLC_ERR_ARG;
    }
    a->configured = true;
    return MFLC_OK;
}

/* Re-reads the controller parameters without touching the tables (gains may change between episodes). */
static int reconfigure_controllers(app_t *a)
{
    qtable_store_t saved[APP_MAX_TABLES];
    uint8_t n = a->n_tables;
    memcpy(saved, a->store, sizeof saved);
    int rc = configure(a);
    memcpy(a->store, saved, sizeof saved);
    a->n_tables = n;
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

/* ------------------------------------------------------------------------------------------ D1 tick */

static void d1_reset_episode(app_t *a)
{
    d1_reset(&a->d1);
    a->have_prev = false;
    a->peak_q16 = 0;
    a->renewals = 0;
    a->in_constraint = false;
    a->d1_prev_section = D1_SWING;
}

/* Emits an EXPERIENCE record for the previous decision (next_action 0xFFFF: terminal). */
static void send_experience(app_t *a, const d1_sensors_t *s, const mflc_hil_cart_t *in, uint32_t next_state,
                            uint16_t next_action, uint8_t events, uint8_t section)
{
    if (!a->have_prev || P(a, MFLC_PARAM_EXPERIENCE) == 0) {
        return;
    }
    (void)s;
    memset(&a->out, 0, sizeof a->out);
    a->out.id = MFLC_MSG_EXPERIENCE;
    mflc_experience_t *e = &a->out.u.experience;
    e->tick = a->tick;
    e->table_id = 0;
    e->state = a->prev_state;
    e->action = a->prev_action;
    e->next_state = next_state;
    e->next_action = next_action;
    e->events = events;
    e->raw[0] = in->x;
    e->raw[1] = in->xdot;
    e->raw[2] = in->theta;
    e->raw[3] = in->omega;
    e->raw[4] = section;
    e->raw[5] = to_raw16(a->peak_q16, 10000);
    e->raw[6] = (int16_t)a->renewals;
    e->raw_len = 7;
    send(a);
}

static void tick_d1(app_t *a, const mflc_hil_cart_t *in)
{
    d1_sensors_t s;
    s.x = from_raw(in->x, 10000);
    s.v = from_raw(in->xdot, 1000);
    s.theta = from_raw(in->theta, 10000);
    s.omega = from_raw(in->omega, 1000);

    failsafe_tick(&a->fs);
    (void)failsafe_guard(&a->fs, s.x, s.theta);
    bool running = a->mode == MFLC_MODE_LOCKSTEP || a->mode == MFLC_MODE_FREE_RUN;
    uint8_t events = 0;

    /* swing displacement from hanging: |pi - |theta|| */
    q16_t disp = q16_abs(q16_sub(Q16_PI, q16_abs(s.theta)));
    if (disp > a->peak_q16) {
        a->peak_q16 = disp;
    }

    /* direct constraint and learning range: an encounter sends the control to initialisation */
    q16_t half = a->axes[0].step / 2;
    bool out_range = s.x < q16_sub(a->axes[0].min, half) || s.x > q16_add(a->axes[0].max, half);
    bool hit = s.x <= P(a, MFLC_PARAM_D1_CX_MIN) || s.x >= P(a, MFLC_PARAM_D1_CX_MAX);
    if ((hit || out_range) && !a->in_constraint) {
        a->in_constraint = true;
        events |= (uint8_t)((hit ? APP_EV_CART : 0u) | (out_range ? APP_EV_RANGE : 0u));
        if (a->d1.section != D1_INIT) {
            d1_request_init(&a->d1);
        }
    } else if (!hit && !out_range) {
        a->in_constraint = false;
    }

    q16_t volts = 0;
    int r = 0;
    uint8_t section = 5;
    if (running) {
        r = d1_step(&a->d1, &s, &volts);
        if (r < 0) {
            volts = 0;
            r = 0;
        }
        section = (uint8_t)(r & D1_SECTION_MASK);
    }
    uint8_t flags = 0;

    if (running && a->n_tables > 0) {
        uint32_t st = 0;
        q16_t sv[2] = {s.x, s.omega};
        if (disc_state_index(a->axes, 2, sv, &st) < 0) {
            st = 0;
        }
        /* leaving the swing section ends the learning trajectory: terminal record */
        if (a->d1_prev_section == D1_SWING && section != D1_SWING) {
            uint8_t ev = (uint8_t)(events | APP_EV_END);
            if (section == D1_INVERTED) {
                ev |= APP_EV_SUCCESS;
            } else if (!(events & (APP_EV_CART | APP_EV_RANGE))) {
                ev |= APP_EV_RENEWALS;
            }
            send_experience(a, &s, in, st, 0xFFFFu, ev, section);
            a->have_prev = false;
            events = 0;
        }
        if (r & D1_FLAG_DECISION) {
            uint32_t act = 0;
            const int16_t *row = qtable_row(&a->store[0], st);
            if (row == NULL || policy_step(&a->policy, row, a->n_actions, &act) < 0) {
                act = a->n_actions / 2u;
            }
            q16_t dx = 0;
            if (disc_axis_value(&a->axes[2], act, &dx) < 0) {
                dx = 0;
            }
            d1_set_dx(&a->d1, dx);
            send_experience(a, &s, in, st, (uint16_t)act, events, section);
            a->have_prev = true;
            a->prev_state = st;
            a->prev_action = (uint16_t)act;
            a->peak_q16 = disp;
            a->renewals++;
            a->decisions++;
            flags |= 8u;
        }
        if (section != D1_SWING) {
            a->renewals = 0;
        }
    }
    a->d1_prev_section = section;

    bool was_safe = failsafe_active(&a->fs);
    volts = failsafe_output(&a->fs, volts, s.x, s.v);
    if (was_safe || !running) {
        if (!running) {
            volts = 0;
        }
        section = was_safe ? 5u : section;
    }
    volts = failsafe_saturate(&a->fs, volts);
    if (was_safe) {
        flags |= 1u;
    }
    if (a->fs.reasons & FAILSAFE_REASON_GUARD) {
        flags |= 2u;
    }

    memset(&a->out, 0, sizeof a->out);
    a->out.id = MFLC_MSG_ACT_CART;
    a->out.u.act_cart.tick = in->tick;
    a->out.u.act_cart.volts = to_raw16(volts, 100);
    a->out.u.act_cart.section = section;
    a->out.u.act_cart.flags = flags;
    send(a);
}

/* Everything that happens at a tick boundary and after a tick: queued updates, swaps, events, telemetry. */
static void after_tick(app_t *a)
{
    for (unsigned t = 0; t < a->n_tables; t++) {
        if (qtable_tick_boundary(&a->store[t])) {
            send_text(a, MFLC_SEVERITY_INFO, APP_EVT_TABLE_SWAPPED, "table swapped at tick boundary");
        }
    }
    uint8_t ev = failsafe_take_events(&a->fs);
    if (ev & FAILSAFE_EVT_ENTERED) {
        a->failsafes++;
        send_text(a, MFLC_SEVERITY_WARNING, APP_EVT_FAILSAFE_ENTERED, "failsafe engaged: host link silent");
    }
    if (ev & FAILSAFE_EVT_RELEASED) {
        send_text(a, MFLC_SEVERITY_NOTICE, APP_EVT_FAILSAFE_RELEASED, "failsafe released: host link back");
    }
    if (ev & FAILSAFE_EVT_GUARD) {
        send_text(a, MFLC_SEVERITY_CRITICAL, APP_EVT_GUARD, "constraint guard: track limit");
    }
    uint32_t tt = (uint32_t)P(a, MFLC_PARAM_TELEMETRY_TICKS);
    if (tt != 0u && a->tick % tt == 0u) {
        qtable_identity_t id;
        qtable_identity(&a->store[0], &id);
        memset(&a->out, 0, sizeof a->out);
        a->out.id = MFLC_MSG_TELEMETRY;
        mflc_telemetry_t *t = &a->out.u.telemetry;
        t->tick = a->tick;
        t->episode = a->episode;
        t->mode = failsafe_active(&a->fs) ? (uint8_t)MFLC_MODE_SAFE : a->mode;
        t->section = a->d1_prev_section;
        t->table_version = id.version;
        t->table_crc32 = id.crc32;
        t->overruns = (uint16_t)failsafe_overruns(&a->fs);
        t->failsafes = (uint16_t)a->failsafes;
        t->rx_errors = (uint16_t)a->rx.errors;
        t->decisions = a->decisions;
        send(a);
    }
}

static void run_tick(app_t *a, const mflc_hil_cart_t *in)
{
    a->tick++;
    tick_d1(a, in);
    after_tick(a);
}

void app_timer_tick(app_t *a)
{
    if (a->mode != MFLC_MODE_FREE_RUN) {
        /* lockstep/idle: the timer only counts link silence while idle is not running ticks */
        return;
    }
    mflc_hil_cart_t in = a->cart_in;
    if (!a->have_sensors) {
        memset(&in, 0, sizeof in);
    }
    run_tick(a, &in);
}

/* ------------------------------------------------------------------------------------------ tables */

static void send_table_status(app_t *a, uint8_t table)
{
    memset(&a->out, 0, sizeof a->out);
    a->out.id = MFLC_MSG_TABLE_STATUS;
    mflc_table_status_t *t = &a->out.u.table_status;
    t->table_id = table;
    if (table >= a->n_tables) {
        t->state = MFLC_TABLE_STATE_REJECTED;
        t->error = MFLC_ERROR_ARG;
        send(a);
        return;
    }
    qtable_store_t *st = &a->store[table];
    qtable_identity_t id;
    qtable_identity(st, &id);
    t->active_version = id.version;
    t->active_crc32 = id.crc32;
    t->error = a->table_error[table];
    uint8_t rx = qtable_rx_state(st);
    if (rx == QTABLE_RX_RECEIVING) {
        t->state = MFLC_TABLE_STATE_RECEIVING;
        uint8_t bm[(QTABLE_MAX_CHUNKS + 7u) / 8u];
        uint32_t n_chunks = 0, n_missing = 0;
        if (qtable_missing(st, bm, sizeof bm, &n_chunks, &n_missing) == 0) {
            uint32_t first = 0;
            while (first < n_chunks && !(bm[first / 8u] & (1u << (first % 8u)))) {
                first++;
            }
            t->missing = (uint16_t)n_missing;
            t->first_missing = (uint16_t)first;
            t->received = (n_chunks - n_missing) * QTABLE_CHUNK_BYTES;
            uint16_t nb = 0;
            for (uint32_t c = first; c < n_chunks && nb < sizeof t->bitmap * 8u; c++, nb++) {
                if (bm[c / 8u] & (1u << (c % 8u))) {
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
    send(a);
}

static void on_table_begin(app_t *a, const mflc_table_begin_t *b)
{
    if (b->table_id >= a->n_tables) {
        send_error(a, MFLC_MSG_TABLE_BEGIN, MFLC_ERROR_ARG, b->table_id);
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
                                                      : b->n_records * ((4u + 2u * b->n_actions + 3u) & ~3u);
        if (want != b->size) {
            qtable_abort(&a->store[b->table_id]);
            rc = MFLC_ERR_DIMS;
        }
    }
    if (rc < 0) {
        a->table_error[b->table_id] = (uint8_t)proto_code(rc);
        uint32_t detail = rc == MFLC_ERR_HASH ? a->disc_hash : (rc == MFLC_ERR_DIMS ? (a->n_states << 8) | a->n_actions : 0u);
        send_error(a, MFLC_MSG_TABLE_BEGIN, proto_code(rc), detail);
        return;
    }
    a->table_error[b->table_id] = 0;
    send_table_status(a, b->table_id);
}

static void on_table_chunk(app_t *a, const mflc_table_chunk_t *c)
{
    if (c->table_id >= a->n_tables) {
        send_error(a, MFLC_MSG_TABLE_CHUNK, MFLC_ERROR_ARG, c->table_id);
        return;
    }
    int rc = qtable_write_chunk(&a->store[c->table_id], c->offset, c->data, c->data_len);
    if (rc < 0) {
        send_error(a, MFLC_MSG_TABLE_CHUNK, proto_code(rc), c->offset);
    }
    /* success is silent: the host asks TABLE_QUERY or commits */
}

static void on_table_commit(app_t *a, const mflc_table_commit_t *c)
{
    if (c->table_id >= a->n_tables) {
        send_error(a, MFLC_MSG_TABLE_COMMIT, MFLC_ERROR_ARG, c->table_id);
        return;
    }
    qtable_store_t *st = &a->store[c->table_id];
    int rc;
    if (qtable_rx_state(st) != QTABLE_RX_RECEIVING) {
        rc = MFLC_ERR_STATE;
    } else if (st->desc[st->active ^ 1u].crc32 != c->crc32 || st->desc[st->active ^ 1u].version != c->version) {
        rc = MFLC_ERR_ARG;
    } else {
        uint32_t n_missing = 0;
        uint8_t bm[(QTABLE_MAX_CHUNKS + 7u) / 8u];
        rc = qtable_missing(st, bm, sizeof bm, NULL, &n_missing);
        if (rc == 0 && n_missing) {
            send_error(a, MFLC_MSG_TABLE_COMMIT, MFLC_ERROR_INCOMPLETE, n_missing);
            send_table_status(a, c->table_id);
            return;
        }
        rc = qtable_commit(st);
    }
    if (rc < 0) {
        a->table_error[c->table_id] = (uint8_t)proto_code(rc);
        send_error(a, MFLC_MSG_TABLE_COMMIT, proto_code(rc), 0);
    }
    send_table_status(a, c->table_id);
}

static void on_table_read(app_t *a, const mflc_table_read_t *r)
{
    if (r->table_id >= a->n_tables || r->length > MFLC_TABLE_CHUNK_SIZE) {
        send_error(a, MFLC_MSG_TABLE_READ, MFLC_ERROR_ARG, r->table_id);
        return;
    }
    qtable_store_t *st = &a->store[r->table_id];
    const qtable_desc_t *d = &st->desc[st->active];
    uint32_t size = d->kind == QTABLE_KIND_DENSE ? 2u * d->n_states * d->n_actions
                                                 : d->n_records * ((4u + 2u * d->n_actions + 3u) & ~3u);
    if (r->offset > size || r->length > size - r->offset) {
        send_error(a, MFLC_MSG_TABLE_READ, MFLC_ERROR_RANGE, size);
        return;
    }
    memset(&a->out, 0, sizeof a->out);
    a->out.id = MFLC_MSG_TABLE_CHUNK;
    a->out.u.table_chunk.table_id = r->table_id;
    a->out.u.table_chunk.offset = r->offset;
    memcpy(a->out.u.table_chunk.data, (const uint8_t *)st->cfg.slot[st->active] + r->offset, r->length);
    a->out.u.table_chunk.data_len = r->length;
    send(a);
}

/* ------------------------------------------------------------------------------------------ dispatch */

static void send_param(app_t *a, int i)
{
    memset(&a->out, 0, sizeof a->out);
    a->out.id = MFLC_MSG_PARAM_VALUE;
    a->out.u.param_value.param_id = mflc_params[i].id;
    a->out.u.param_value.type = mflc_params[i].type;
    a->out.u.param_value.value = a->params[i];
    a->out.u.param_value.min = mflc_params[i].min;
    a->out.u.param_value.max = mflc_params[i].max;
    send(a);
}

static void on_param_set(app_t *a, const mflc_param_set_t *p)
{
    int i = param_index(p->param_id);
    if (i < 0) {
        send_error(a, MFLC_MSG_PARAM_SET, MFLC_ERROR_PARAM, p->param_id);
        return;
    }
    const mflc_param_info_t *info = &mflc_params[i];
    if (p->value < info->min || p->value > info->max) {
        send_error(a, MFLC_MSG_PARAM_SET, MFLC_ERROR_RANGE, p->param_id);
        return;
    }
    if (info->idle_only && a->mode != MFLC_MODE_IDLE) {
        send_error(a, MFLC_MSG_PARAM_SET, MFLC_ERROR_STATE, p->param_id);
        return;
    }
    int32_t old = a->params[i];
    a->params[i] = p->value;
    int rc = info->idle_only ? configure(a) : reconfigure_controllers(a);
    if (rc < 0) {
        a->params[i] = old;
        (void)(info->idle_only ? configure(a) : reconfigure_controllers(a));
        send_error(a, MFLC_MSG_PARAM_SET, MFLC_ERROR_RANGE, p->param_id);
        return;
    }
    send_param(a, i);
}

static void on_mode(app_t *a, const mflc_mode_t *m)
{
    if (m->mode > MFLC_MODE_FREE_RUN || m->policy > MFLC_POLICY_ROULETTE) {
        send_error(a, MFLC_MSG_MODE, MFLC_ERROR_RANGE, m->mode);
        return;
    }
    if (!a->configured) {
        send_error(a, MFLC_MSG_MODE, MFLC_ERROR_STATE, 0);
        return;
    }
    if (policy_set_kind(&a->policy, m->policy) < 0) {
        send_error(a, MFLC_MSG_MODE, MFLC_ERROR_RANGE, m->policy);
        return;
    }
    /* epsilon on the wire: 65535 = 1; the core takes probability * 65536 */
    a->policy.cfg.epsilon_q16 = m->epsilon == 0xFFFFu ? 65536u : m->epsilon;
    if (m->seed != 0u) {
        pcg32_seed(&a->policy.rng, m->seed, 54u);
    }
    if (a->mode == MFLC_MODE_IDLE && m->mode != MFLC_MODE_IDLE) {
        d1_reset_episode(a);
    }
    a->mode = m->mode;
    send_heartbeat(a);
}

static void on_episode(app_t *a, const mflc_episode_t *e)
{
    a->episode = e->episode;
    if (e->command == 1u) {
        d1_reset_episode(a);
    } else if (e->command == 2u || e->command == 3u) {
        /* the host ends the episode (e.g. a pendulum-tip constraint it detected): terminal record */
        if (a->have_prev) {
            mflc_hil_cart_t in = a->cart_in;
            d1_sensors_t s;
            memset(&s, 0, sizeof s);
            uint32_t st = 0;
            q16_t sv[2] = {from_raw(in.x, 10000), from_raw(in.omega, 1000)};
            if (disc_state_index(a->axes, 2, sv, &st) < 0) {
                st = 0;
            }
            uint8_t ev = (uint8_t)(APP_EV_END | (e->command == 3u ? APP_EV_TIP : 0u));
            send_experience(a, &s, &in, st, 0xFFFFu, ev, a->d1_prev_section);
            a->have_prev = false;
        }
        if (e->command == 3u) {
            d1_request_init(&a->d1);
        }
    } else {
        send_error(a, MFLC_MSG_EPISODE, MFLC_ERROR_RANGE, e->command);
        return;
    }
    send_heartbeat(a);
}

static void handle(app_t *a)
{
    mflc_msg_t *m = &a->in;
    if (m->id == MFLC_MSG_HELLO) {
        bool match = m->u.hello.protocol_version == MFLC_PROTOCOL_VERSION && m->u.hello.schema_hash == MFLC_SCHEMA_HASH;
        uint32_t nonce = m->u.hello.nonce;
        if (!match) {
            send_error(a, MFLC_MSG_HELLO, MFLC_ERROR_VERSION, MFLC_SCHEMA_HASH);
        }
        a->paired = match;
        memset(&a->out, 0, sizeof a->out);
        a->out.id = MFLC_MSG_HELLO_ACK;
        mflc_hello_ack_t *h = &a->out.u.hello_ack;
        h->protocol_version = MFLC_PROTOCOL_VERSION;
        h->schema_hash = MFLC_SCHEMA_HASH;
        h->nonce = nonce;
        h->build_id = MFLC_BUILD_ID;
        h->board = port_board();
        h->design = (uint8_t)P(a, MFLC_PARAM_DESIGN);
        h->max_tables = APP_MAX_TABLES;
        h->table_capacity = APP_SLOT_BYTES;
        h->max_payload = MFLC_MAX_PAYLOAD;
        send(a);
        failsafe_link_alive(&a->fs);
        return;
    }
    if (!a->paired) {
        send_error(a, m->id, MFLC_ERROR_VERSION, MFLC_SCHEMA_HASH);
        return;
    }
    if (m->id != MFLC_MSG_HIL_CART) {
        failsafe_link_alive(&a->fs);
    }
    switch (m->id) {
    case MFLC_MSG_HEARTBEAT: send_heartbeat(a); break;
    case MFLC_MSG_HIL_CART:
        a->cart_in = m->u.hil_cart;
        a->have_sensors = true;
        if (a->mode == MFLC_MODE_LOCKSTEP || a->mode == MFLC_MODE_IDLE) {
            mflc_hil_cart_t in = m->u.hil_cart;
            run_tick(a, &in);
        }
        break;
    case MFLC_MSG_TABLE_BEGIN: on_table_begin(a, &m->u.table_begin); break;
    case MFLC_MSG_TABLE_CHUNK: on_table_chunk(a, &m->u.table_chunk); break;
    case MFLC_MSG_TABLE_COMMIT: on_table_commit(a, &m->u.table_commit); break;
    case MFLC_MSG_TABLE_QUERY: send_table_status(a, m->u.table_query.table_id); break;
    case MFLC_MSG_TABLE_READ: on_table_read(a, &m->u.table_read); break;
    case MFLC_MSG_Q_UPDATE: {
        const mflc_q_update_t *q = &m->u.q_update;
        int rc = q->table_id < a->n_tables ? qtable_queue_update(&a->store[q->table_id], q->state, q->action, q->value)
                                           : MFLC_ERR_ARG;
        if (rc < 0) {
            send_error(a, MFLC_MSG_Q_UPDATE, proto_code(rc), q->state);
        }
        break;
    }
    case MFLC_MSG_PARAM_GET: {
        int i = param_index(m->u.param_get.param_id);
        if (i < 0) {
            send_error(a, MFLC_MSG_PARAM_GET, MFLC_ERROR_PARAM, m->u.param_get.param_id);
        } else {
            send_param(a, i);
        }
        break;
    }
    case MFLC_MSG_PARAM_SET: on_param_set(a, &m->u.param_set); break;
    case MFLC_MSG_MODE: on_mode(a, &m->u.mode); break;
    case MFLC_MSG_EPISODE: on_episode(a, &m->u.episode); break;
    default: send_error(a, m->id, MFLC_ERROR_UNKNOWN_MSG, 0); break;
    }
}

void app_feed(app_t *a, const uint8_t *bytes, size_t len)
{
    for (size_t i = 0; i < len; i++) {
        int rc = mflc_deframer_push(&a->rx, bytes[i], &a->in);
        if (rc == 1) {
            handle(a);
        }
    }
}

void app_run(void)
{
    static app_t app;
    static uint8_t buf[64];
    app_init(&app);
    /* a leading delimiter ends whatever the line held before boot */
    static const uint8_t zero = 0;
    port_link_write(&zero, 1);
    for (;;) {
        size_t n = port_link_read(buf, sizeof buf);
        if (n) {
            app_feed(&app, buf, n);
            continue;
        }
        if (port_tick_due()) {
            app_timer_tick(&app);
            if (port_tick_due()) {
                failsafe_overrun(&app.fs);
            }
            continue;
        }
        port_idle();
    }
}
