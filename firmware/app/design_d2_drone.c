/* design_d2_drone.c - D2 drone (seed 3.3): rapid position control among obstacles by three knowledges.
 *
 * Tables 0, 1, 2 are Q_roll, Q_pitch, Q_yaw over s = (x, y, vx, vy): x on d2d_x_*, y on d2d_y_*, vx and vy on
 * d2d_v_* (Table 3.5: -10..10 step 2 -> 11 points each, 11^4 = 14,641 states; z = 1 m is held by the
 * vehicle and is not a state axis), actions theta_T on d2d_a_* (-0.25..0.25 step 0.05 -> 11). They are
 * SPARSE (qtable.h, kind 1, default value 0): a dense int16 table would be 322 KB. The core's
 * d2_drone_step requests a decision every d2d_renew ticks (1 s) outside d2d_capture of the goal
 * (EPISODE.target = goal x, y [1e-3 m]); d2_drone_decide draws roll, pitch, yaw in that order with the
 * configured policy, and the deciding tick already outputs the new angles. Within the capture radius the
 * position PDs fly (ACT_DRONE flags bit4) and no decision is taken. EXPERIENCE: at every decision three
 * records (tables 0, 1, 2: same state / next_state, each with its own action) for the previous decision;
 * entering the capture circle ends the learning trajectory (success, next_action 0xFFFF), as does EPISODE
 * end (the host detects collisions and range exits and ends the episode).
 */
#include <string.h>

#include "app_internal.h"

#define P(id) app_param(a, MFLC_PARAM_##id)

static int d2d_configure(app_t *a)
{
    app_d2d_t *d = &a->u.d2d;
    int rc;
    d->axes[0] = (disc_axis_t){P(D2D_X_MIN), P(D2D_X_MAX), P(D2D_X_STEP)};
    d->axes[1] = (disc_axis_t){P(D2D_Y_MIN), P(D2D_Y_MAX), P(D2D_Y_STEP)};
    d->axes[2] = (disc_axis_t){P(D2D_V_MIN), P(D2D_V_MAX), P(D2D_V_STEP)};
    d->axes[3] = d->axes[2];
    d->axes[4] = (disc_axis_t){P(D2D_A_MIN), P(D2D_A_MAX), P(D2D_A_STEP)};
    uint32_t ns, na, h;
    if ((rc = disc_state_count(d->axes, 4, &ns)) < 0 || (rc = disc_axis_bins(&d->axes[4], &na)) < 0 ||
        (rc = disc_hash_ordered(d->axes, 4, &d->axes[4], 1, DISC_ORDER_CENTRE_OUT, &h)) < 0) {
        return rc;
    }
    for (unsigned t = 0; t < 3u; t++) {
        if ((rc = app_table_init(a, t, QTABLE_KIND_SPARSE, ns, na, h)) < 0) {
            return rc;
        }
    }
    memset(&d->cfg, 0, sizeof d->cfg);
    q16_t lim = P(D2D_MAX_ANGLE);
    d->cfg.pd_x = app_pd_cfg(P(D2D_X_KP), P(D2D_X_KD), lim);
    d->cfg.pd_y = app_pd_cfg(P(D2D_Y_KP), P(D2D_Y_KD), lim);
    d->cfg.capture_radius = P(D2D_CAPTURE);
    d->cfg.renew_ticks = (uint32_t)P(D2D_RENEW);
    d->cfg.max_angle = lim;
    d->cfg.yaw_hold = P(D2D_YAW_HOLD);
    d->cfg.pd_latch = P(D2D_PD_LATCH) != 0;
    return d2_drone_init(&d->ctrl, &d->cfg, app_from_raw(d->goal_mm[0], 1000), app_from_raw(d->goal_mm[1], 1000));
}

static void d2d_reset(app_t *a)
{
    app_d2d_t *d = &a->u.d2d;
    d2_drone_config_t cfg = d->cfg;
    d->goal_mm[0] = a->episode_target[0];
    d->goal_mm[1] = a->episode_target[1];
    /* the goal comes with EPISODE start; a valid configuration cannot fail here */
    if (d2_drone_init(&d->ctrl, &cfg, app_from_raw(d->goal_mm[0], 1000), app_from_raw(d->goal_mm[1], 1000)) < 0) {
        d2_drone_reset(&d->ctrl);
    }
    d->have_prev = false;
    d->mode = D2_DRONE_LEARNED;
}

/* Integer square root (floor) of a 64-bit value. */
static uint32_t isqrt64(uint64_t v)
{
    uint64_t r = 0, bit = (uint64_t)1 << 62;
    while (bit > v) {
        bit >>= 2;
    }
    while (bit != 0u) {
        if (v >= r + bit) {
            v -= r + bit;
            r = (r >> 1) + bit;
        } else {
            r >>= 1;
        }
        bit >>= 2;
    }
    return (uint32_t)r;
}

/* Horizontal distance to the goal [1e-3 m], saturated to int16. */
static int16_t d2d_dist_mm(const app_d2d_t *d, const mflc_hil_drone_t *in)
{
    int64_t dx = (int64_t)d->goal_mm[0] - in->pos[0];
    int64_t dy = (int64_t)d->goal_mm[1] - in->pos[1];
    uint32_t r = isqrt64((uint64_t)(dx * dx) + (uint64_t)(dy * dy));
    return (int16_t)(r > 32767u ? 32767u : r);
}

static uint32_t d2d_state(const app_d2d_t *d, const d2_drone_sensors_t *s)
{
    q16_t sv[4] = {s->x, s->y, s->vx, s->vy};
    uint32_t st = 0;
    if (disc_state_index(d->axes, 4, sv, &st) < 0) {
        st = 0;
    }
    return st;
}

static bool d2d_out_of_range(const app_d2d_t *d, const d2_drone_sensors_t *s)
{
    q16_t v[2] = {s->x, s->y};
    for (unsigned i = 0; i < 2u; i++) {
        q16_t half = d->axes[i].step / 2;
        if (v[i] < q16_sub(d->axes[i].min, half) || v[i] > q16_add(d->axes[i].max, half)) {
            return true;
        }
    }
    return false;
}

/* Experience of the previous decision ending in st (three records; act NULL: terminal). */
static void d2d_experience(app_t *a, const mflc_hil_drone_t *in, uint32_t st, const uint32_t *act, uint8_t events)
{
    app_d2d_t *d = &a->u.d2d;
    if (!d->have_prev) {
        return;
    }
    int16_t raw[MFLC_RAW_D2_DRONE_COUNT] = {
        [MFLC_RAW_D2_DRONE_X] = in->pos[0],
        [MFLC_RAW_D2_DRONE_Y] = in->pos[1],
        [MFLC_RAW_D2_DRONE_VX] = in->vel[0],
        [MFLC_RAW_D2_DRONE_VY] = in->vel[1],
        [MFLC_RAW_D2_DRONE_Z] = in->pos[2],
        [MFLC_RAW_D2_DRONE_DIST_PREV] = d->prev_dist_mm,
        [MFLC_RAW_D2_DRONE_DIST_NOW] = d2d_dist_mm(d, in),
        [MFLC_RAW_D2_DRONE_MODE] = (int16_t)d->mode,
        [MFLC_RAW_D2_DRONE_GOAL_X] = d->goal_mm[0],
        [MFLC_RAW_D2_DRONE_GOAL_Y] = d->goal_mm[1],
    };
    for (unsigned t = 0; t < 3u; t++) {
        app_send_experience(a, (uint8_t)t, d->prev_state, d->prev_act[t], st,
                            act ? (uint16_t)act[t] : MFLC_ACTION_TERMINAL, events, raw, MFLC_RAW_D2_DRONE_COUNT);
    }
}

static void d2d_sensors(const mflc_hil_drone_t *in, d2_drone_sensors_t *s)
{
    s->x = app_from_raw(in->pos[0], 1000);
    s->y = app_from_raw(in->pos[1], 1000);
    s->z = app_from_raw(in->pos[2], 1000);
    s->vx = app_from_raw(in->vel[0], 1000);
    s->vy = app_from_raw(in->vel[1], 1000);
    s->vz = app_from_raw(in->vel[2], 1000);
}

static void d2d_end(app_t *a, uint8_t why)
{
    app_d2d_t *d = &a->u.d2d;
    const mflc_hil_drone_t *in = &a->sensor.u.hil_drone;
    d2_drone_sensors_t s;
    d2d_sensors(in, &s);
    uint8_t ev = (uint8_t)(APP_EV_END | why | (d2d_out_of_range(d, &s) ? APP_EV_RANGE : 0u));
    d2d_experience(a, in, d2d_state(d, &s), NULL, ev);
    d->have_prev = false;
}

static void d2d_tick(app_t *a, bool running)
{
    app_d2d_t *d = &a->u.d2d;
    const mflc_hil_drone_t *in = &a->sensor.u.hil_drone;
    d2_drone_sensors_t s;
    d2d_sensors(in, &s);
    d2_attitude_t att = {0, 0, 0};
    uint8_t flags = 0;
    if (running && !failsafe_active(&a->fs)) {
        int r = d2_drone_step(&d->ctrl, &s, &att);
        if (r < 0) {
            att.roll = att.pitch = 0;
            att.yaw = d->cfg.yaw_hold;
            r = D2_DRONE_PD;
        }
        uint8_t mode = (uint8_t)(r & D2_DRONE_MODE_MASK);
        uint32_t st = d2d_state(d, &s);
        if (mode == D2_DRONE_PD && d->mode != D2_DRONE_PD) {
            /* reached the capture circle: the learned trajectory ends in success */
            d->mode = mode;
            d2d_experience(a, in, st, NULL, APP_EV_SUCCESS);
            d->have_prev = false;
        }
        d->mode = mode;
        if (r & D2_DRONE_FLAG_DECISION) {
            const int16_t *rows[3];
            uint32_t act[3] = {0, 0, 0};
            bool ok = true;
            for (unsigned t = 0; t < 3u; t++) {
                rows[t] = t < a->n_tables ? qtable_row(&a->store[t], st) : NULL;
                ok = ok && rows[t] != NULL;
            }
            if (!ok || d2_drone_decide(&d->ctrl, &a->policy, rows, a->n_actions[0], &d->axes[4], act) < 0) {
                act[0] = act[1] = act[2] = 0u; /* level: action 0 in centre-out order */
                d2_drone_set_targets(&d->ctrl, 0, 0, 0);
            }
            att = d->ctrl.learned; /* the deciding tick flies the new angles */
            uint8_t ev = d2d_out_of_range(d, &s) ? APP_EV_RANGE : 0u;
            d2d_experience(a, in, st, act, ev);
            d->have_prev = true;
            d->prev_state = st;
            for (unsigned t = 0; t < 3u; t++) {
                d->prev_act[t] = (uint16_t)act[t];
            }
            d->prev_dist_mm = d2d_dist_mm(d, in);
            a->decisions++;
            flags |= MFLC_ACT_DRONE_FLAGS_DECISION;
        }
        if (mode == D2_DRONE_PD) {
            flags |= MFLC_ACT_DRONE_FLAGS_PD;
        }
        a->section = mode == D2_DRONE_PD ? MFLC_SECTION_INVERTED : MFLC_SECTION_SWING;
    } else {
        /* idle or failsafe: level attitude at the hover thrust (the vehicle holds its altitude) */
        att.yaw = d->cfg.yaw_hold;
        a->section = failsafe_active(&a->fs) ? MFLC_SECTION_SAFE : MFLC_SECTION_IDLE;
    }
    if (failsafe_active(&a->fs)) {
        flags |= MFLC_ACT_DRONE_FLAGS_FAILSAFE;
    }

    mflc_act_drone_t *o = APP_OUT(a, MFLC_MSG_ACT_DRONE, act_drone);
    o->tick = in->tick;
    o->att[0] = app_to_raw16(att.roll, 10000);
    o->att[1] = app_to_raw16(att.pitch, 10000);
    o->att[2] = app_to_raw16(att.yaw, 10000);
    int64_t th = ((int64_t)P(D2D_THRUST) * 65535 + 32768) / 65536;
    o->thrust = (uint16_t)(th < 0 ? 0 : (th > 65535 ? 65535 : th));
    o->flags = flags;
    app_send_act(a);
}

const app_design_t app_design_d2_drone = {
    .sensor_msg = MFLC_MSG_HIL_DRONE,
    .configure = d2d_configure,
    .reset = d2d_reset,
    .end = d2d_end,
    .tick = d2d_tick,
};
