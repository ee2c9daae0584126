/* control_d2.c - D2 control functions: lean-angle PD with V_out budgets (Table 3.2) and the drone selector. */
#include "control.h"

#include <stddef.h>

/* Initialise the lean controller (IDLE). */
int d2_lean_init(d2_lean_t *c, const d2_lean_config_t *cfg)
{
    if (c == NULL || cfg == NULL || cfg->hold_mode > D2_HOLD_STABILISE) return MFLC_ERR_ARG;
    int rc = pd_init(&c->pd, &cfg->lean_pd);
    if (rc != MFLC_OK) return rc;
    c->cfg = *cfg;
    d2_lean_reset(c);
    return MFLC_OK;
}

/* Back to IDLE. */
void d2_lean_reset(d2_lean_t *c)
{
    pd_reset(&c->pd);
    c->phase = D2_IDLE;
    c->theta_t[0] = c->theta_t[1] = 0;
    c->vout[0] = c->vout[1] = 0;
    c->v_sum = 0;
    c->hold_latched = false;
    c->x_hold = 0;
}

/* Skip phases whose budget is already spent (a zero budget runs no tick). */
static void d2_lean_advance(d2_lean_t *c)
{
    while ((c->phase == D2_ACCEL || c->phase == D2_DECEL) && c->v_sum >= (int64_t)c->vout[c->phase - D2_ACCEL]) {
        c->phase++;
        c->v_sum = 0;
    }
}

/* Start one operation: (theta_T1, V_out1) then (theta_T2, V_out2). */
int d2_lean_start(d2_lean_t *c, q16_t theta_t1, q16_t vout1, q16_t theta_t2, q16_t vout2)
{
    if (c == NULL) return MFLC_ERR_ARG;
    if (vout1 < 0 || vout2 < 0) return MFLC_ERR_RANGE;
    c->theta_t[0] = theta_t1;
    c->theta_t[1] = theta_t2;
    c->vout[0] = vout1;
    c->vout[1] = vout2;
    c->v_sum = 0;
    c->phase = D2_ACCEL;
    c->hold_latched = false;
    d2_lean_advance(c);
    return MFLC_OK;
}

/* HOLD with the stabiliser: V = k_th theta + k_w omega + k_x (x - x_hold) + k_v xdot (the position term from the
 * tick the cart has braked to |xdot| <= hold_v_latch), products summed exactly in Q32.32 (int64), rounded to
 * Q16.16 and saturated to the lean PD's output range. */
static q16_t d2_hold_stabilise(d2_lean_t *c, const d1_sensors_t *s)
{
    if (!c->hold_latched && q16_abs(s->v) <= c->cfg.hold_v_latch) {
        c->x_hold = s->x;
        c->hold_latched = true;
    }
    const q16_t *k = c->cfg.hold_k;
    int64_t acc = (int64_t)k[0] * q16_wrap_pi(s->theta) + (int64_t)k[1] * s->omega + (int64_t)k[3] * s->v;
    if (c->hold_latched) acc += (int64_t)k[2] * q16_sub(s->x, c->x_hold);
    int64_t v = q16_round_shift16(acc);
    const pd_config_t *pc = &c->cfg.lean_pd;
    c->pd.saturated = v > pc->out_max || v < pc->out_min;
    if (v > pc->out_max) v = pc->out_max;
    if (v < pc->out_min) v = pc->out_min;
    return (q16_t)v;
}

/* One tick of the lean controller (fig. 3.7). */
int d2_lean_step(d2_lean_t *c, const d1_sensors_t *s, q16_t *volts_out)
{
    if (c == NULL || s == NULL || volts_out == NULL) return MFLC_ERR_ARG;
    uint8_t ran = c->phase;
    q16_t ref = 0;
    if (ran == D2_ACCEL || ran == D2_DECEL) ref = c->theta_t[ran - D2_ACCEL];
    q16_t u = 0;
    if (ran == D2_HOLD && c->cfg.hold_mode == D2_HOLD_STABILISE) {
        u = d2_hold_stabilise(c, s);
    } else if (ran != D2_IDLE) {
        u = pd_step(&c->pd, ref, q16_wrap_pi(s->theta), s->omega);
    }
    *volts_out = u;
    if (ran == D2_ACCEL || ran == D2_DECEL) {
        c->v_sum += q16_abs(u); /* V_out = sum over samples of |V| (seed fig. 3.8, Table 3.1) */
        d2_lean_advance(c);
    }
    return (int)ran;
}

/* Initialise the drone selector. */
int d2_drone_init(d2_drone_t *c, const d2_drone_config_t *cfg, q16_t goal_x, q16_t goal_y)
{
    if (c == NULL || cfg == NULL || cfg->renew_ticks == 0u || cfg->max_angle < 0 || cfg->capture_radius < 0) {
        return MFLC_ERR_ARG;
    }
    c->cfg = *cfg;
    int rc = pd_init(&c->px, &cfg->pd_x);
    if (rc == MFLC_OK) rc = pd_init(&c->py, &cfg->pd_y);
    if (rc != MFLC_OK) return rc;
    c->goal_x = goal_x;
    c->goal_y = goal_y;
    d2_drone_reset(c);
    return MFLC_OK;
}

/* New episode. */
void d2_drone_reset(d2_drone_t *c)
{
    pd_reset(&c->px);
    pd_reset(&c->py);
    c->learned.roll = c->learned.pitch = c->learned.yaw = 0;
    c->ticks = 0u;
    c->started = false;
    c->captured = false;
    c->mode = D2_DRONE_LEARNED;
}

/* One tick of the drone selector. */
int d2_drone_step(d2_drone_t *c, const d2_drone_sensors_t *s, d2_attitude_t *out)
{
    if (c == NULL || s == NULL || out == NULL) return MFLC_ERR_ARG;
    const d2_drone_config_t *k = &c->cfg;
    int64_t ex = (int64_t)c->goal_x - s->x;
    int64_t ey = (int64_t)c->goal_y - s->y;
    int64_t r = k->capture_radius;
    /* |e|^2 < r^2 in Q32.32: each |e| is clamped to 2^31 LSB so each square < 2^62 and the sum fits */
    if (ex > INT32_MAX) ex = INT32_MAX;
    if (ex < -(int64_t)INT32_MAX) ex = -(int64_t)INT32_MAX;
    if (ey > INT32_MAX) ey = INT32_MAX;
    if (ey < -(int64_t)INT32_MAX) ey = -(int64_t)INT32_MAX;
    uint64_t d2 = (uint64_t)(ex * ex) + (uint64_t)(ey * ey);
    bool near = d2 < (uint64_t)(r * r);
    if (near) c->captured = true;
    if (k->pd_latch && c->captured) near = true; /* latched: the PD keeps the vehicle once it was captured */
    int flags = 0;
    q16_t lim = k->max_angle;
    if (near) {
        if (c->mode != D2_DRONE_PD) {
            pd_reset(&c->px);
            pd_reset(&c->py);
        }
        c->mode = D2_DRONE_PD;
        out->pitch = q16_clamp(pd_step(&c->px, c->goal_x, s->x, s->vx), q16_neg(lim), lim);
        out->roll = q16_clamp(pd_step(&c->py, c->goal_y, s->y, s->vy), q16_neg(lim), lim);
        out->yaw = k->yaw_hold;
    } else {
        if (c->mode != D2_DRONE_LEARNED) c->started = false; /* left the capture circle: decide at once */
        c->mode = D2_DRONE_LEARNED;
        if (!c->started || c->ticks >= k->renew_ticks) {
            flags |= D2_DRONE_FLAG_DECISION;
            c->ticks = 0u;
        }
        c->ticks++;
        *out = c->learned;
    }
    c->started = true;
    return (int)c->mode | flags;
}

/* Apply the selected target angles. */
void d2_drone_set_targets(d2_drone_t *c, q16_t roll, q16_t pitch, q16_t yaw)
{
    q16_t lim = c->cfg.max_angle;
    c->learned.roll = q16_clamp(roll, q16_neg(lim), lim);
    c->learned.pitch = q16_clamp(pitch, q16_neg(lim), lim);
    c->learned.yaw = q16_clamp(yaw, q16_neg(lim), lim);
}

/* Select roll, pitch and yaw target angles from the three knowledges and apply them. The actions are in
 * centre-out order (disc_centre_out_bin): action 0 is the level angle, so an unvisited state flies level. */
int d2_drone_decide(d2_drone_t *c, policy_t *p, const int16_t *const rows[3], uint32_t n_actions,
                    const disc_axis_t *angle_axis, uint32_t *actions_out)
{
    if (c == NULL || p == NULL || rows == NULL || angle_axis == NULL) return MFLC_ERR_ARG;
    q16_t ang[3];
    for (uint32_t k = 0u; k < 3u; k++) {
        uint32_t a;
        uint32_t bin = 0u;
        int rc = policy_step(p, rows[k], n_actions, &a);
        if (rc == MFLC_OK) rc = disc_centre_out_bin(n_actions, a, &bin);
        if (rc == MFLC_OK) rc = disc_axis_value(angle_axis, bin, &ang[k]);
        if (rc != MFLC_OK) return rc;
        if (actions_out != NULL) actions_out[k] = a;
    }
    d2_drone_set_targets(c, ang[0], ang[1], ang[2]);
    return MFLC_OK;
}
