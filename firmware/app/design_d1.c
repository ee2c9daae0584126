/* design_d1.c - D1 (chapter 2): substitute-target swing-up of the cart-pendulum through the firmware.
 *
 * Table 0 is the knowledge Q(s, dx), s = (x, omega) on the grid of Table 2.4 (parameters d1_x_*, d1_w_*),
 * dx on d1_dx_*. Each tick: sensors -> constraint check -> d1_step (control.h) -> on a decision request,
 * recognise s, select dx with the policy, x_T = x + dx (eq. 2.1), and stream the experience of the previous
 * decision. Leaving the swing section ends the learning trajectory with a terminal record (success when
 * it entered the inverted section). Raw experience fields (int16): x [1e-4 m], xdot [1e-3 m/s],
 * theta [1e-4 rad], omega [1e-3 rad/s] at this tick, section, peak swing displacement |pi - |theta||
 * since the previous decision [1e-4 rad], renewals in this swing.
 */
#include <string.h>

#include "app_internal.h"

#define P(id) app_param(a, MFLC_PARAM_##id)

static int d1_configure(app_t *a)
{
    app_d1_t *d = &a->u.d1;
    q16_t vlim = P(V_LIMIT);
    int rc;
    d->axes[0] = (disc_axis_t){P(D1_X_MIN), P(D1_X_MAX), P(D1_X_STEP)};
    d->axes[1] = (disc_axis_t){P(D1_W_MIN), P(D1_W_MAX), P(D1_W_STEP)};
    d->axes[2] = (disc_axis_t){P(D1_DX_MIN), P(D1_DX_MAX), P(D1_DX_STEP)};
    uint32_t ns, na, h;
    if ((rc = disc_state_count(d->axes, 2, &ns)) < 0 || (rc = disc_axis_bins(&d->axes[2], &na)) < 0 ||
        (rc = disc_hash(d->axes, 2, &d->axes[2], 1, &h)) < 0) {
        return rc;
    }
    if ((rc = app_table_init(a, 0, QTABLE_KIND_DENSE, ns, na, h)) < 0) {
        return rc;
    }
    d1_config_t dc;
    memset(&dc, 0, sizeof dc);
    dc.swing_pd = app_pd_cfg(P(D1_SWING_KP), P(D1_SWING_KD), vlim);
    dc.pole_pd = app_pd_cfg(P(D1_POLE_KP), P(D1_POLE_KD), vlim);
    dc.cart_pd = app_pd_cfg(P(D1_CART_KP), P(D1_CART_KD), vlim);
    dc.init_pd = app_pd_cfg(P(D1_INIT_KP), P(D1_INIT_KD), vlim);
    dc.init_damp = P(D1_INIT_DAMP);
    dc.capture_angle = P(D1_CAPTURE);
    dc.release_angle = P(D1_RELEASE);
    dc.inverted_hold_ticks = (uint32_t)P(D1_HOLD_TICKS);
    dc.max_renewals = (uint32_t)P(D1_MAX_RENEWALS);
    dc.x_home = 0;
    dc.home_tol = P(D1_HOME_TOL);
    dc.home_v_tol = P(D1_HOME_V_TOL);
    dc.home_omega_tol = P(D1_HOME_W_TOL);
    dc.renew = (uint8_t)P(D1_RENEW);
    dc.reach_tol = P(D1_REACH_TOL);
    dc.max_ticks = (uint32_t)P(D1_MAX_TICKS);
    dc.v_min = -vlim;
    dc.v_max = vlim;
    return d1_init(&d->ctrl, &dc);
}

static void d1_episode_reset(app_t *a)
{
    app_d1_t *d = &a->u.d1;
    d1_reset(&d->ctrl);
    d->have_prev = false;
    d->peak = 0;
    d->renewals = 0;
    d->in_constraint = false;
    d->prev_section = D1_SWING;
}

static void d1_sensors(const mflc_hil_cart_t *in, d1_sensors_t *s)
{
    s->x = app_from_raw(in->x, 10000);
    s->v = app_from_raw(in->xdot, 1000);
    s->theta = app_from_raw(in->theta, 10000);
    s->omega = app_from_raw(in->omega, 1000);
}

static uint32_t d1_state(const app_d1_t *d, const d1_sensors_t *s)
{
    uint32_t st = 0;
    q16_t sv[2] = {s->x, s->omega};
    if (disc_state_index(d->axes, 2, sv, &st) < 0) {
        st = 0;
    }
    return st;
}

/* Experience of the previous decision ending in state st (next_action 0xFFFF: terminal). */
static void d1_experience(app_t *a, const mflc_hil_cart_t *in, uint32_t st, uint16_t next_action, uint8_t events,
                          uint8_t section)
{
    app_d1_t *d = &a->u.d1;
    if (!d->have_prev) {
        return;
    }
    int16_t raw[7] = {in->x, in->xdot, in->theta, in->omega, (int16_t)section, app_to_raw16(d->peak, 10000),
                      (int16_t)d->renewals};
    app_send_experience(a, 0, d->prev_state, d->prev_action, st, next_action, events, raw, 7);
}

static void d1_end(app_t *a, uint8_t why)
{
    app_d1_t *d = &a->u.d1;
    const mflc_hil_cart_t *in = &a->sensor.u.hil_cart;
    d1_sensors_t s;
    d1_sensors(in, &s);
    d1_experience(a, in, d1_state(d, &s), 0xFFFFu, (uint8_t)(APP_EV_END | why), d->prev_section);
    d->have_prev = false;
    if (why & APP_EV_TIP) {
        d1_request_init(&d->ctrl);
    }
}

static void d1_tick(app_t *a, bool running)
{
    app_d1_t *d = &a->u.d1;
    const mflc_hil_cart_t *in = &a->sensor.u.hil_cart;
    d1_sensors_t s;
    d1_sensors(in, &s);
    (void)failsafe_guard(&a->fs, s.x, s.theta);
    uint8_t events = 0;

    q16_t disp = q16_abs(q16_sub(Q16_PI, q16_abs(s.theta)));
    if (disp > d->peak) {
        d->peak = disp;
    }

    /* direct constraint and learning range: an encounter sends the control to initialisation */
    q16_t half = d->axes[0].step / 2;
    bool out_range = s.x < q16_sub(d->axes[0].min, half) || s.x > q16_add(d->axes[0].max, half);
    bool hit = s.x <= P(D1_CX_MIN) || s.x >= P(D1_CX_MAX);
    if ((hit || out_range) && !d->in_constraint) {
        d->in_constraint = true;
        events |= (uint8_t)((hit ? APP_EV_CART : 0u) | (out_range ? APP_EV_RANGE : 0u));
        if (d->ctrl.section != D1_INIT) {
            d1_request_init(&d->ctrl);
        }
    } else if (!hit && !out_range) {
        d->in_constraint = false;
    }

    q16_t volts = 0;
    int r = 0;
    uint8_t section = 5;
    uint8_t flags = 0;
    if (running) {
        r = d1_step(&d->ctrl, &s, &volts);
        if (r < 0) {
            volts = 0;
            r = 0;
        }
        section = (uint8_t)(r & D1_SECTION_MASK);
        uint32_t st = d1_state(d, &s);
        if (d->prev_section == D1_SWING && section != D1_SWING) {
            uint8_t ev = (uint8_t)(events | APP_EV_END);
            if (section == D1_INVERTED) {
                ev |= APP_EV_SUCCESS;
            } else if (!(events & (APP_EV_CART | APP_EV_RANGE))) {
                ev |= APP_EV_RENEWALS;
            }
            d1_experience(a, in, st, 0xFFFFu, ev, section);
            d->have_prev = false;
            events = 0;
        }
        if (r & D1_FLAG_DECISION) {
            uint32_t act = app_select(a, 0, st, a->n_actions[0]);
            q16_t dx = 0;
            if (disc_axis_value(&d->axes[2], act, &dx) < 0) {
                dx = 0;
            }
            d1_set_dx(&d->ctrl, dx);
            d1_experience(a, in, st, (uint16_t)act, events, section);
            d->have_prev = true;
            d->prev_state = st;
            d->prev_action = (uint16_t)act;
            d->peak = disp;
            d->renewals++;
            a->decisions++;
            flags |= 8u;
        }
        if (section != D1_SWING) {
            d->renewals = 0;
        }
        d->prev_section = section;
    }
    volts = app_safe_output(a, volts, s.x, s.v, running, &flags);
    if (flags & 1u) {
        section = 5;
    }
    a->section = section;

    memset(&a->out, 0, sizeof a->out);
    a->out.id = MFLC_MSG_ACT_CART;
    a->out.u.act_cart.tick = in->tick;
    a->out.u.act_cart.volts = app_to_raw16(volts, 100);
    a->out.u.act_cart.section = section;
    a->out.u.act_cart.flags = flags;
    app_send(a);
}

const app_design_t app_design_d1 = {
    .sensor_msg = MFLC_MSG_HIL_CART,
    .configure = d1_configure,
    .reset = d1_episode_reset,
    .end = d1_end,
    .tick = d1_tick,
};
