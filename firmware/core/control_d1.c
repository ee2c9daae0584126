/* control_d1.c - D1 control function: the fixed-point twin of host/mflc/learning/d1.py (D1Runner.run_trial,
 * _hold, initialise and the control laws, thresholds and geometry they use). See control.h for the state
 * machine; docs/D1_DESIGN.md for the design. Integer only, no heap. */
#include "control.h"

#include <stddef.h>
#include <string.h>

/* ------------------------------------------------------------------------------------------ the parts */

/* Round an exact Q32.32 sum to Q16.16 and saturate to +-v_limit (the reference's _sat). */
static q16_t d1_volts(const d1_config_t *k, int64_t acc)
{
    int64_t v = q16_round_shift16(acc);
    if (v > k->v_limit) return k->v_limit;
    if (v < -(int64_t)k->v_limit) return -k->v_limit;
    return (q16_t)v;
}

static int64_t prod(q16_t a, q16_t b)
{
    return (int64_t)a * (int64_t)b;
}

/* d1.swing_pd: V = Kp (x_T - x) - Kd xdot. */
q16_t d1_swing_pd(const d1_config_t *k, q16_t x_target, q16_t x, q16_t xdot)
{
    return d1_volts(k, prod(k->swing_kp, q16_sub(x_target, x)) - prod(k->swing_kd, xdot));
}

/* d1.stabiliser: V = k_th theta + k_w omega + k_x (x - x_ref) + k_v xdot. */
q16_t d1_stabiliser(const d1_config_t *k, q16_t x_ref, const d1_sensors_t *s)
{
    return d1_volts(k, prod(k->stab_k_theta, s->theta) + prod(k->stab_k_omega, s->omega) +
                           prod(k->stab_k_x, q16_sub(s->x, x_ref)) + prod(k->stab_k_xdot, s->v));
}

bool d1_swing_within(const d1_config_t *k, q16_t theta, q16_t omega, q16_t amplitude)
{
    const q16_t wmax = Q16_INT(128);
    q16_t w = omega > wmax ? wmax : (omega < -wmax ? -wmax : omega);
    int64_t den = 2 * (int64_t)k->w0 * (int64_t)k->w0; /* Q32.32 */
    if (den <= 0) return true;
    int64_t kin = q16_div_round64((int64_t)w * (int64_t)w * 65536, den); /* omega^2 / (2 w0^2), Q16.16 */
    int64_t c = (int64_t)q16_cos(q16_sub(Q16_PI, q16_abs(theta))) - kin;
    if (c <= -(int64_t)Q16_ONE) return amplitude >= Q16_PI;
    return c >= (int64_t)q16_cos(amplitude);
}

/* d1.init_control: V = Kp_i (x_goal - x) - Kd_i xdot + k_att_w omega cos(theta) + k_att sin(theta), x_goal = x0
 * when the swing amplitude <= park_swing, else release_x (the cart parks there while the swing is large). */
q16_t d1_init_control(const d1_config_t *k, const d1_sensors_t *s)
{
    q16_t goal = d1_swing_within(k, s->theta, s->omega, k->park_swing) ? k->x0 : k->release_x;
    q16_t wc = q16_mul(s->omega, q16_cos(s->theta));
    return d1_volts(k, prod(k->init_kp, q16_sub(goal, s->x)) - prod(k->init_kd, s->v) + prod(k->init_att_w, wc) +
                           prod(k->init_att, q16_sin(s->theta)));
}

/* d1.swing_angle: pi - |theta|. */
q16_t d1_swing_angle(q16_t theta)
{
    return q16_sub(Q16_PI, q16_abs(theta));
}

/* d1.init_done: cart at x0 and at rest, pendulum hanging still. */
bool d1_init_done(const d1_config_t *k, const d1_sensors_t *s)
{
    return q16_abs(q16_sub(s->x, k->x0)) < k->done_x && q16_abs(s->v) < k->done_xdot &&
           d1_swing_angle(s->theta) < k->done_swing && q16_abs(s->omega) < k->done_omega;
}

/* d1.in_capture_region */
bool d1_in_capture_region(const d1_config_t *k, q16_t theta, q16_t omega)
{
    return q16_abs(theta) < k->capture_angle && q16_abs(omega) < k->capture_omega;
}

/* d1.is_over_speed */
bool d1_is_over_speed(const d1_config_t *k, q16_t theta, q16_t omega)
{
    return q16_abs(theta) < k->over_speed_angle && q16_abs(omega) >= k->capture_omega;
}

/* d1.bottom_crossing: the hanging vertical passed between two samples (theta changes sign beyond pi/2). */
bool d1_bottom_crossing(q16_t theta_prev, q16_t theta)
{
    return q16_abs(theta_prev) > Q16_HALF_PI && q16_abs(theta) > Q16_HALF_PI && ((theta_prev > 0) != (theta > 0));
}

/* d1.constraint_hit: cart outside the open interval, or the tip strictly inside a box. */
uint8_t d1_constraint_hit(const d1_config_t *k, q16_t x, q16_t theta)
{
    if (k->cart_on && !(k->cart_min < x && x < k->cart_max)) return D1_EV_CART;
    if (k->n_boxes != 0u) {
        q16_t tx = q16_add(x, q16_mul(k->pole_length, q16_sin(theta)));
        q16_t ty = q16_mul(k->pole_length, q16_cos(theta));
        for (unsigned i = 0; i < k->n_boxes && i < D1_MAX_BOXES; i++) {
            const d1_box_t *b = &k->box[i];
            if (b->x0 < tx && tx < b->x1 && b->y0 < ty && ty < b->y1) return D1_EV_TIP;
        }
    }
    return 0u;
}

/* d1.out_of_learning_range: outside the closed learning range. */
bool d1_out_of_learning_range(const d1_config_t *k, q16_t x)
{
    return !(k->learn_min <= x && x <= k->learn_max);
}

/* d1.Recognition.cluster */
uint32_t d1_cluster(const d1_ctrl_t *c, q16_t x, q16_t omega)
{
    uint32_t ix = 0, iw = 0;
    if (disc_axis_index(&c->cfg.x_axis, x, &ix) < 0) ix = 0;
    if (disc_axis_index(&c->cfg.w_axis, omega, &iw) < 0) iw = 0;
    return ix * c->n_w + iw;
}

/* ------------------------------------------------------------------------------------------ set-up */

int d1_init(d1_ctrl_t *c, const d1_config_t *cfg)
{
    if (c == NULL || cfg == NULL) return MFLC_ERR_ARG;
    uint32_t nx = 0, nw = 0, na = 0;
    if (disc_axis_bins(&cfg->x_axis, &nx) < 0 || disc_axis_bins(&cfg->w_axis, &nw) < 0 ||
        disc_axis_bins(&cfg->dx_axis, &na) < 0) {
        return MFLC_ERR_ARG;
    }
    if (cfg->v_limit <= 0 || cfg->renew_max_ticks == 0u || cfg->trial_ticks == 0u || cfg->init_ticks == 0u ||
        cfg->mode > D1_MODE_EPISODES || cfg->n_boxes > D1_MAX_BOXES || cfg->learn_min > cfg->learn_max ||
        cfg->transport_speed < 0 || cfg->w0 <= 0 || na > 0xFFFEu || (uint64_t)nx * nw > 0xFFFFFFFFu) {
        return MFLC_ERR_ARG;
    }
    memset(c, 0, sizeof *c);
    c->cfg = *cfg;
    c->n_x = nx;
    c->n_w = nw;
    c->n_actions = na;
    d1_reset(c);
    return MFLC_OK;
}

void d1_reset(d1_ctrl_t *c)
{
    c->trial = 0u;
    c->section = D1_WAIT;
    c->start_pending = true;
}

void d1_start(d1_ctrl_t *c)
{
    c->section = D1_WAIT;
    c->start_pending = true;
}

/* ------------------------------------------------------------------------------------------ trial */

/* dx[a] = min + round(a (max - min) / (n - 1)), half away from zero: the grid points interpolated between the
 * Q16.16 end points (within 1 LSB of the float grid min + a * step), instead of min + a * step_q16, which
 * drifts by a * (step rounding) (2.7e-5 m = 2.2 mV of swing PD at a = 8 on the Table 2.4 axis). */
static q16_t d1_dx(const d1_ctrl_t *c, uint32_t a)
{
    const disc_axis_t *ax = &c->cfg.dx_axis;
    if (c->n_actions <= 1u) return ax->min;
    int64_t span = ((int64_t)ax->max - ax->min) * (int64_t)a;
    int64_t d = (int64_t)c->n_actions - 1;
    return q16_sat32((int64_t)ax->min + q16_div_round64(span, d));
}

/* The substitute target of action a from cart position x (eq. 2.1), clipped into the guard interval when one is
 * set (d1.py guard_target): a target beyond a constraint is never commanded. */
static q16_t d1_target(const d1_ctrl_t *c, q16_t x, uint32_t a)
{
    q16_t xt = q16_add(x, d1_dx(c, a));
    const d1_config_t *k = &c->cfg;
    if (k->target_on) {
        if (xt < k->target_min) xt = k->target_min;
        if (xt > k->target_max) xt = k->target_max;
    }
    return xt;
}

/* The decision of a knowledge renewal, taken on the tick after it (control.h: SWING). */
static void take_decision(d1_ctrl_t *c, d1_select_fn select, void *ctx, d1_tick_t *out)
{
    uint32_t a = select != NULL ? select(ctx, c->state) : c->n_actions / 2u;
    if (a >= c->n_actions) a = c->n_actions / 2u;
    c->action = (uint16_t)a;
    c->x_target = d1_target(c, c->decide_x, a);
    c->decide_pending = false;
    out->flags |= D1_TICK_DECISION;
}

static void trial_start(d1_ctrl_t *c, const d1_sensors_t *s, d1_select_fn select, void *ctx, d1_tick_t *out)
{
    c->trial++;
    c->section = D1_SWING;
    c->decide_pending = false;
    c->state = d1_cluster(c, s->x, s->omega);
    uint32_t a = select != NULL ? select(ctx, c->state) : c->n_actions / 2u;
    if (a >= c->n_actions) a = c->n_actions / 2u;
    c->action = (uint16_t)a;
    c->x_target = d1_target(c, s->x, a);
    c->renewals = 1u;
    c->since = 0u;
    c->trial_ticks = 0u;
    c->swing_max = d1_swing_angle(s->theta);
    c->swing_start = c->swing_max;
    c->over_speed = false;
    c->theta_prev = s->theta;
    c->hold = 0u;
    out->flags |= D1_TICK_DECISION | D1_TICK_TRIAL_START;
}

/* The record of the current decision (state, action) with the interval's quantities. */
static void fill_record(const d1_ctrl_t *c, d1_record_t *r)
{
    memset(r, 0, sizeof *r);
    r->state = c->state;
    r->action = c->action;
    r->swing_max = c->swing_max;
    r->x_target = c->x_target;
    r->swing_start = c->swing_start;
    r->trial = c->trial;
    r->renewals = (uint16_t)(c->renewals > 0xFFFFu ? 0xFFFFu : c->renewals);
    r->events = c->over_speed ? (uint8_t)D1_EV_OVER_SPEED : (uint8_t)0u;
}

/* The next free record of this tick (at most two per tick: a renewal, then a terminal record). */
static d1_record_t *new_record(const d1_ctrl_t *c, d1_tick_t *out)
{
    d1_record_t *r = &out->rec[out->n_records < 2u ? out->n_records : 1u];
    if (out->n_records < 2u) out->n_records++;
    fill_record(c, r);
    return r;
}

static void enter_init(d1_ctrl_t *c, const d1_sensors_t *s)
{
    c->section = D1_INIT;
    c->init_n = 0u;
    c->upright = q16_abs(s->theta) < c->cfg.fall_angle;
    c->x_ref = (int64_t)s->x * 65536;
}

/* Fills the terminal record and moves to INIT (continuous) or WAIT (episodes). */
static void trial_end(d1_ctrl_t *c, const d1_sensors_t *s, uint8_t events, uint8_t reason, bool to_init,
                      d1_tick_t *out, d1_record_t *rec)
{
    d1_record_t *r = rec;
    if (r == NULL) {
        r = new_record(c, out);
    } else {
        fill_record(c, r);
    }
    r->next_state = d1_cluster(c, s->x, s->omega);
    r->next_action = D1_NO_ACTION;
    if (c->decide_pending) { /* ended from outside (d1_abort) between a renewal and its decision */
        r->action = D1_NO_ACTION;
        c->decide_pending = false;
    }
    r->events = (uint8_t)(r->events | D1_EV_END | events);
    r->reason = reason;
    if (to_init && c->cfg.mode == D1_MODE_CONTINUOUS) {
        enter_init(c, s);
    } else {
        c->section = D1_WAIT;
    }
    r->section = c->section;
    if (out != NULL) out->flags |= D1_TICK_TRIAL_END;
}

/* A SWING tick after the trial's first (run_trial's loop body after the step). */
static void swing_tick(d1_ctrl_t *c, const d1_sensors_t *s, d1_tick_t *out)
{
    const d1_config_t *k = &c->cfg;
    c->since++;
    c->trial_ticks++;
    q16_t sw = d1_swing_angle(s->theta);
    if (sw > c->swing_max) c->swing_max = sw;
    uint8_t hit = d1_constraint_hit(k, s->x, s->theta);
    bool range = d1_out_of_learning_range(k, s->x);
    if (hit != 0u || range) {
        trial_end(c, s, (uint8_t)(hit | (range ? D1_EV_RANGE : 0u)),
                  hit != 0u ? (uint8_t)D1_REASON_CONSTRAINT : (uint8_t)D1_REASON_RANGE, true, out, NULL);
        return;
    }
    if (d1_in_capture_region(k, s->theta, s->omega)) {
        c->section = D1_INVERTED;
        c->hold = 0u;
        if (k->hold_ticks == 0u) trial_end(c, s, D1_EV_SUCCESS, D1_REASON_INVERTED, true, out, NULL);
        return;
    }
    if (d1_is_over_speed(k, s->theta, s->omega)) c->over_speed = true;
    bool crossing = d1_bottom_crossing(c->theta_prev, s->theta);
    c->theta_prev = s->theta;
    if (c->trial_ticks >= k->trial_ticks) {
        trial_end(c, s, 0u, D1_REASON_TIME, true, out, NULL);
        return;
    }
    if ((crossing && c->since >= k->renew_min_ticks) || c->since >= k->renew_max_ticks) {
        uint32_t s_next = d1_cluster(c, s->x, s->omega);
        if (k->renewal_limit != 0u && c->renewals >= k->renewal_limit) {
            trial_end(c, s, D1_EV_RENEWALS, D1_REASON_RENEWALS, true, out, NULL);
            return;
        }
        d1_record_t *r = new_record(c, out);
        r->next_state = s_next;
        r->next_action = D1_PENDING_ACTION;
        r->reason = D1_REASON_RENEWAL;
        r->section = D1_SWING;
        c->renewals++;
        r->renewals = (uint16_t)(c->renewals > 0xFFFFu ? 0xFFFFu : c->renewals);
        c->swing_max = sw;
        c->over_speed = false;
        c->state = s_next;
        c->decide_pending = true;
        c->decide_x = s->x;
        c->since = 0u;
    }
}

/* A HOLD tick after the capture tick (_hold's checks after each step). */
static void hold_tick(d1_ctrl_t *c, const d1_sensors_t *s, d1_tick_t *out)
{
    const d1_config_t *k = &c->cfg;
    uint8_t hit = d1_constraint_hit(k, s->x, s->theta);
    if (hit != 0u) {
        trial_end(c, s, hit, D1_REASON_CONSTRAINT, true, out, NULL);
    } else if (q16_abs(s->theta) > k->fall_angle) {
        trial_end(c, s, 0u, D1_REASON_FELL, true, out, NULL);
    } else if (c->hold >= k->hold_ticks) {
        trial_end(c, s, D1_EV_SUCCESS, D1_REASON_INVERTED, true, out, NULL);
    }
}

/* One iteration of initialise(): the output, or a trial start (init_done) or the timeout. */
static q16_t init_tick(d1_ctrl_t *c, const d1_sensors_t *s, d1_select_fn select, void *ctx, d1_tick_t *out)
{
    const d1_config_t *k = &c->cfg;
    if (c->init_n > 0u) {
        if (c->init_n >= k->init_ticks) {
            c->section = D1_WAIT;
            out->flags |= D1_TICK_INIT_TIMEOUT;
            return 0;
        }
        if (c->upright && q16_abs(s->theta) > k->fall_angle) c->upright = false;
    }
    q16_t v;
    if (c->upright) {
        /* step = transport_speed * 0.01 s in Q32.32: speed (Q16.16) * 2^16 / 100, rounded */
        int64_t step = fixp_sdivmod64((int64_t)k->transport_speed * 65536 + 50, 100, NULL);
        int64_t rel = (int64_t)k->release_x * 65536;
        int64_t d = rel - c->x_ref;
        int64_t ad = d < 0 ? -d : d;
        if (ad <= step && q16_abs(q16_sub(s->x, k->release_x)) < k->done_x) c->upright = false;
        c->x_ref += d > step ? step : (d < -step ? -step : d);
        q16_t xr = q16_sat32((c->x_ref + 32768) >> 16);
        v = d1_stabiliser(k, xr, s);
    } else {
        if (d1_init_done(k, s)) {
            trial_start(c, s, select, ctx, out);
            return d1_swing_pd(k, c->x_target, s->x, s->v);
        }
        v = d1_init_control(k, s);
    }
    c->init_n++;
    return v;
}

int d1_step(d1_ctrl_t *c, const d1_sensors_t *s_in, d1_select_fn select, void *ctx, q16_t *volts_out, d1_tick_t *out)
{
    if (c == NULL || s_in == NULL || volts_out == NULL || out == NULL) return MFLC_ERR_ARG;
    memset(out, 0, sizeof *out);
    d1_sensors_t s = *s_in;
    if (s.theta > Q16_PI || s.theta < -Q16_PI) s.theta = q16_wrap_pi(s.theta);
    const d1_config_t *k = &c->cfg;

    /* a renewal's decision, deferred from the last tick: the table now holds the update of what it closed */
    if (c->decide_pending) {
        if (c->section == D1_SWING) {
            take_decision(c, select, ctx, out);
        } else {
            c->decide_pending = false;
        }
    }

    /* checks on this tick's observation (section transitions) */
    if (c->start_pending) {
        c->start_pending = false;
        trial_start(c, &s, select, ctx, out);
    } else if (c->section == D1_SWING) {
        swing_tick(c, &s, out);
    } else if (c->section == D1_INVERTED) {
        hold_tick(c, &s, out);
    }

    /* the output of the section in force */
    q16_t v = 0;
    switch (c->section) {
    case D1_SWING:
        v = d1_swing_pd(k, c->x_target, s.x, s.v);
        break;
    case D1_INVERTED:
        v = d1_stabiliser(k, c->x_target, &s);
        c->hold++;
        break;
    case D1_INIT:
        v = init_tick(c, &s, select, ctx, out);
        break;
    default:
        v = 0;
        break;
    }
    out->section = c->section;
    if (c->section == D1_WAIT) out->flags |= D1_TICK_WAITING;
    *volts_out = v;
    return MFLC_OK;
}

int d1_abort(d1_ctrl_t *c, const d1_sensors_t *s_in, uint8_t events, uint8_t reason, bool to_init, d1_record_t *rec)
{
    if (c == NULL || s_in == NULL || rec == NULL) return 0;
    d1_sensors_t s = *s_in;
    if (s.theta > Q16_PI || s.theta < -Q16_PI) s.theta = q16_wrap_pi(s.theta);
    c->start_pending = false;
    if (c->section == D1_SWING || c->section == D1_INVERTED) {
        trial_end(c, &s, events, reason, to_init, NULL, rec);
        return 1;
    }
    if (to_init && c->cfg.mode == D1_MODE_CONTINUOUS) {
        if (c->section != D1_INIT) enter_init(c, &s);
    } else {
        c->section = D1_WAIT;
    }
    return 0;
}
