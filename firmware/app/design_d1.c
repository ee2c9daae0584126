/* design_d1.c - D1 (chapter 2): substitute-target swing-up of the cart-pendulum through the firmware.
 *
 * The firmware acts, the host learns. The trial state machine of control.h (the fixed-point twin of
 * host/mflc/learning/d1.py: D1Runner.run_trial / _hold / initialise) runs every tick on the HIL_CART frame;
 * decisions select from table 0 (Q(s, dx), int16 Q3.12, s = ix * 15 + iw on the Table 2.4 grid of
 * d1_x_* / d1_w_*, dx on d1_dx_*) with the policy and seed of MODE. The host computes every reward and
 * sends Q_UPDATEs, which the table store applies at the next tick boundary.
 *
 * EXPERIENCE CONTRACT (table_id 0; also firmware/app/README.md, section D1)
 * -------------------------------------------------------------------------
 * Renewal record: at every knowledge renewal except a trial's first decision:
 *     state = s of the previous decision, action = a, next_state = s' recognised now, next_action = 0xFFFE
 *     (pending: a' is selected at the start of the next tick, after the host's Q_UPDATE of (s, a) sent on
 *     receipt of this record has been applied at the tick boundary; the next record's action is a'),
 *     events = bit7 if an over-speed was seen during the interval, raw[7] = 0.
 * Terminal record: when a trial ends: next_action = 0xFFFF (action = 0xFFFF too when the host ended the trial
 *     between a renewal and its decision: nothing to update), events bit5 (END) plus
 *     bit0 success (captured and held d1_hold_ticks), bit1 cart constraint, bit2 tip constraint,
 *     bit3 out of the learning range, bit6 renewal limit reached (the reference bootstraps from next_state
 *     then), bit7 over speed in the interval; next_state = the state recognised at that tick; raw[7] says why:
 *     1 inverted (success), 2 constraint (cart/tip, swing or hold), 3 range, 4 renewals, 5 time (d1_trial_ticks,
 *     or EPISODE end from the host), 6 fell during the hold (|theta| > d1_fall_angle).
 * raw int16 (11 values): [0] x [1e-4 m], [1] xdot [1e-3 m/s], [2] theta [1e-4 rad], [3] omega [1e-3 rad/s]
 *     of this tick's frame, [4] section after the event (0 wait, 1 swing, 2 inverted, 3 init), [5] swing_max
 *     of the interval (max of pi - |theta| since the decision (s, a), the decision tick included) [1e-4 rad],
 *     [6] decisions taken in this trial (a renewal record counts a'), [7] reason (above), [8] x_T of the
 *     decision (s, a) [1e-4 m], [9] trial number, low 16 bits (1 = the first since MODE left IDLE),
 *     [10] swing angle at the trial's first decision [1e-4 rad] (the host's initial "previous swing").
 * The host's reward: d1_reward(cfg, Interval(swing_max=raw[5]/1e4, over_speed=bit7, captured=bit0,
 *     constraint=bits1|2|3, timeout=bit6 or (reason 5 and reward_timeout != 0)), prev_swing); reason 6
 *     (fell) is reward_over_speed * r; then eq. 2.2 with s' = next_state for renewals and bit6, none
 *     (terminal) otherwise (bootstrap_terminal = false); prev_swing starts at raw[10] and follows
 *     swing_reference after each renewal record.
 * Sequencing: d1_mode 0 (continuous): trial -> initialisation -> trial on its own (d1_renewal_limit applies);
 *     d1_mode 1 (episodes): after the terminal record the firmware outputs 0 V with ACT_CART flags bit4 and
 *     waits for EPISODE start; the host resets the plant and does not apply that tick's output.
 *     Initialisation beyond d1_init_ticks: TEXT (code 8, APP_EVT_D1_INIT_TIMEOUT), 0 V, ACT_CART flags bit4
 *     (operator reset needed) until EPISODE start; the host resets the plant to the initial state (no
 *     EXPERIENCE: the trial's terminal record was already sent).
 *     EPISODE end ends a running trial (terminal record, reason 5) and waits; EPISODE initialise ends it
 *     as a tip constraint (bit2, reason 2) and initialises (continuous) or waits (episodes).
 * ACT_CART: section as raw[4] (5 = failsafe), flags bit3 = a decision this tick, bit4 = waiting for
 *     EPISODE start (episode over / operator reset needed).
 */
#include <string.h>

#include "app_internal.h"

#define P(id) app_param(a, MFLC_PARAM_##id)

/* A packed parameter: two int16 values, raw = (lo & 0xFFFF) | (hi << 16). */
static void unpack(int32_t v, int32_t *lo, int32_t *hi)
{
    int32_t l = (int32_t)((uint32_t)v & 0xFFFFu);
    *lo = l >= 32768 ? l - 65536 : l;
    *hi = v >> 16;
}

static int d1_configure(app_t *a)
{
    d1_config_t k;
    memset(&k, 0, sizeof k);
    int32_t lo, hi;
    k.x_axis = (disc_axis_t){P(D1_X_MIN), P(D1_X_MAX), P(D1_X_STEP)};
    k.w_axis = (disc_axis_t){P(D1_W_MIN), P(D1_W_MAX), P(D1_W_STEP)};
    k.dx_axis = (disc_axis_t){P(D1_DX_MIN), P(D1_DX_MAX), P(D1_DX_STEP)};
    disc_axis_t st[2] = {k.x_axis, k.w_axis};
    uint32_t ns, na, h;
    int rc;
    if ((rc = disc_state_count(st, 2, &ns)) < 0 || (rc = disc_axis_bins(&k.dx_axis, &na)) < 0 ||
        (rc = disc_hash(st, 2, &k.dx_axis, 1, &h)) < 0) {
        return rc;
    }
    if ((rc = app_table_init(a, 0, QTABLE_KIND_DENSE, ns, na, h)) < 0) {
        return rc;
    }
    k.v_limit = P(V_LIMIT);
    k.swing_kp = P(D1_SWING_KP);
    k.swing_kd = P(D1_SWING_KD);
    k.stab_k_theta = P(D1_STAB_K_THETA);
    k.stab_k_omega = P(D1_STAB_K_OMEGA);
    k.stab_k_x = P(D1_STAB_K_X);
    k.stab_k_xdot = P(D1_STAB_K_XDOT);
    k.init_kp = P(D1_INIT_KP);
    k.init_kd = P(D1_INIT_KD);
    k.init_att_w = P(D1_INIT_ATT_W);
    k.init_att = P(D1_INIT_ATT);
    unpack(P(D1_CAPTURE), &lo, &hi);
    k.capture_angle = app_from_raw(lo, 1000);
    k.capture_omega = app_from_raw(hi, 1000);
    unpack(P(D1_ANGLES), &lo, &hi);
    k.over_speed_angle = app_from_raw(lo, 1000);
    k.fall_angle = app_from_raw(hi, 1000);
    unpack(P(D1_PARK), &lo, &hi);
    k.park_swing = app_from_raw(lo, 1000);
    k.w0 = app_from_raw(hi, 1000);
    k.transport_speed = P(D1_TRANSPORT_SPEED);
    k.release_x = P(D1_RELEASE_X);
    k.x0 = P(D1_X0);
    unpack(P(D1_DONE_CART), &lo, &hi);
    k.done_x = app_from_raw(lo, 1000);
    k.done_xdot = app_from_raw(hi, 1000);
    unpack(P(D1_DONE_POLE), &lo, &hi);
    k.done_swing = app_from_raw(lo, 1000);
    k.done_omega = app_from_raw(hi, 1000);
    uint32_t rt = (uint32_t)P(D1_RENEW_TICKS);
    k.renew_min_ticks = rt & 0xFFFFu;
    k.renew_max_ticks = rt >> 16;
    k.hold_ticks = (uint32_t)P(D1_HOLD_TICKS);
    k.trial_ticks = (uint32_t)P(D1_TRIAL_TICKS);
    k.renewal_limit = (uint32_t)P(D1_RENEWAL_LIMIT);
    k.init_ticks = (uint32_t)P(D1_INIT_TICKS);
    unpack(P(D1_LEARN_RANGE), &lo, &hi);
    k.learn_min = app_from_raw(lo, 1000);
    k.learn_max = app_from_raw(hi, 1000);
    unpack(P(D1_CART_RANGE), &lo, &hi);
    k.cart_on = lo < hi;
    k.cart_min = app_from_raw(lo, 1000);
    k.cart_max = app_from_raw(hi, 1000);
    unpack(P(D1_TARGET_RANGE), &lo, &hi);
    k.target_on = lo < hi;
    k.target_min = app_from_raw(lo, 1000);
    k.target_max = app_from_raw(hi, 1000);
    static const uint16_t box_ids[D1_MAX_BOXES][2] = {{MFLC_PARAM_D1_TIP1_X, MFLC_PARAM_D1_TIP1_Y},
                                                      {MFLC_PARAM_D1_TIP2_X, MFLC_PARAM_D1_TIP2_Y}};
    for (unsigned i = 0; i < D1_MAX_BOXES; i++) {
        int32_t y0, y1;
        unpack(app_param(a, box_ids[i][0]), &lo, &hi);
        unpack(app_param(a, box_ids[i][1]), &y0, &y1);
        if (lo < hi && y0 < y1) {
            d1_box_t *b = &k.box[k.n_boxes++];
            b->x0 = app_from_raw(lo, 1000);
            b->x1 = app_from_raw(hi, 1000);
            b->y0 = app_from_raw(y0, 1000);
            b->y1 = app_from_raw(y1, 1000);
        }
    }
    k.pole_length = P(D1_POLE_LENGTH);
    k.mode = (uint8_t)P(D1_MODE);
    if (a->keep_tables) {
        /* a controller parameter changed while running: keep the trial state, take the new numbers */
        d1_ctrl_t *c = &a->u.d1.ctrl;
        d1_ctrl_t tmp;
        if ((rc = d1_init(&tmp, &k)) < 0) return rc;
        c->cfg = tmp.cfg;
        c->n_x = tmp.n_x;
        c->n_w = tmp.n_w;
        c->n_actions = tmp.n_actions;
        return MFLC_OK;
    }
    return d1_init(&a->u.d1.ctrl, &k);
}

static void d1_sensors(const mflc_hil_cart_t *in, d1_sensors_t *s)
{
    s->x = app_from_raw(in->x, 10000);
    s->v = app_from_raw(in->xdot, 1000);
    s->theta = app_from_raw(in->theta, 10000);
    s->omega = app_from_raw(in->omega, 1000);
}

/* MODE from IDLE: a fresh run (trial counter 0); EPISODE start: the next tick starts a trial. */
static void d1_episode_reset(app_t *a)
{
    if (a->mode == MFLC_MODE_IDLE) {
        d1_reset(&a->u.d1.ctrl);
    } else {
        d1_start(&a->u.d1.ctrl);
    }
}

static void d1_send_record(app_t *a, const mflc_hil_cart_t *in, const d1_record_t *r)
{
    int16_t raw[MFLC_RAW_D1_SWINGUP_COUNT] = {
        [MFLC_RAW_D1_SWINGUP_X] = in->x,
        [MFLC_RAW_D1_SWINGUP_XDOT] = in->xdot,
        [MFLC_RAW_D1_SWINGUP_THETA] = in->theta,
        [MFLC_RAW_D1_SWINGUP_OMEGA] = in->omega,
        [MFLC_RAW_D1_SWINGUP_SECTION] = (int16_t)r->section,
        [MFLC_RAW_D1_SWINGUP_SWING_MAX] = app_to_raw16(r->swing_max, 10000),
        [MFLC_RAW_D1_SWINGUP_DECISIONS] = (int16_t)(r->renewals > 32767u ? 32767u : r->renewals),
        [MFLC_RAW_D1_SWINGUP_REASON] = (int16_t)r->reason,
        [MFLC_RAW_D1_SWINGUP_X_TARGET] = app_to_raw16(r->x_target, 10000),
        [MFLC_RAW_D1_SWINGUP_TRIAL] = (int16_t)(uint16_t)(r->trial & 0xFFFFu),
        [MFLC_RAW_D1_SWINGUP_SWING_START] = app_to_raw16(r->swing_start, 10000),
    };
    app_send_experience(a, 0, r->state, r->action, r->next_state, r->next_action, r->events, raw,
                        MFLC_RAW_D1_SWINGUP_COUNT);
}

/* EPISODE end (why 0) or initialise (why APP_EV_TIP: a tip constraint the host saw). */
static void d1_end(app_t *a, uint8_t why)
{
    const mflc_hil_cart_t *in = &a->sensor.u.hil_cart;
    d1_sensors_t s;
    d1_sensors(in, &s);
    d1_record_t r;
    bool tip = (why & APP_EV_TIP) != 0u;
    if (d1_abort(&a->u.d1.ctrl, &s, tip ? (uint8_t)D1_EV_TIP : (uint8_t)0u,
                 tip ? (uint8_t)D1_REASON_CONSTRAINT : (uint8_t)D1_REASON_TIME, tip, &r)) {
        d1_send_record(a, in, &r);
    }
}

static uint32_t d1_select_cb(void *ctx, uint32_t state)
{
    app_t *a = ctx;
    a->decisions++;
    return app_select(a, 0, state, a->n_actions[0]);
}

static void d1_tick(app_t *a, bool running)
{
    d1_ctrl_t *c = &a->u.d1.ctrl;
    const mflc_hil_cart_t *in = &a->sensor.u.hil_cart;
    d1_sensors_t s;
    d1_sensors(in, &s);
    bool guarded = (a->fs.reasons & FAILSAFE_REASON_GUARD) != 0u;
    (void)failsafe_guard(&a->fs, s.x, s.theta);
    if (running && !guarded && (a->fs.reasons & FAILSAFE_REASON_GUARD) != 0u) {
        /* the hard limit ends the trial the learned control was in (the hold does not check the learning
         * range): a terminal record, out of range, tells the learner; the rig waits to be put back */
        d1_record_t r;
        if (d1_abort(c, &s, D1_EV_RANGE, D1_REASON_RANGE, false, &r)) d1_send_record(a, in, &r);
    }

    q16_t volts = 0;
    uint8_t section = D1_WAIT;
    uint8_t flags = 0;
    if (running) {
        d1_tick_t t;
        if (d1_step(c, &s, d1_select_cb, a, &volts, &t) < 0) {
            volts = 0;
            memset(&t, 0, sizeof t);
        }
        for (unsigned i = 0; i < t.n_records; i++) {
            d1_send_record(a, in, &t.rec[i]);
        }
        if (t.flags & D1_TICK_INIT_TIMEOUT) {
            app_send_text(a, MFLC_SEVERITY_WARNING, APP_EVT_D1_INIT_TIMEOUT,
                         "init timeout: reset needed");
        }
        section = t.section;
        if (t.flags & D1_TICK_DECISION) flags |= MFLC_ACT_CART_FLAGS_DECISION;
        if (t.flags & D1_TICK_WAITING) flags |= MFLC_ACT_CART_FLAGS_WAIT_RESET;
    }
    volts = app_safe_output(a, volts, s.x, s.v, running, &flags);
    if (flags & MFLC_ACT_CART_FLAGS_FAILSAFE) {
        section = MFLC_SECTION_SAFE;
    }
    a->section = section;

    app_send_act_cart(a, in->tick, volts, section, flags);
}

const app_design_t app_design_d1 = {
    .sensor_msg = MFLC_MSG_HIL_CART,
    .configure = d1_configure,
    .reset = d1_episode_reset,
    .end = d1_end,
    .tick = d1_tick,
};
