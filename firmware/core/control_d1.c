/* control_d1.c - D1 control function: swing (eq. 2.1 substitute targets), inverted and initialisation sections. */
#include "control.h"

#include <stddef.h>

/* Enter a section: clear the PDs it uses and its tick counter. */
static void d1_enter(d1_ctrl_t *c, uint8_t section)
{
    c->section = section;
    c->ticks_in_section = 0u;
    switch (section) {
    case D1_SWING:
        pd_reset(&c->swing);
        c->need_decision = true;
        c->renewals = 0u;
        c->ticks_since_decision = 0u;
        break;
    case D1_INVERTED:
        pd_reset(&c->pole);
        pd_reset(&c->cart);
        break;
    default:
        pd_reset(&c->init);
        c->init_requested = false;
        break;
    }
}

/* Initialise the D1 controller. */
int d1_init(d1_ctrl_t *c, const d1_config_t *cfg)
{
    if (c == NULL || cfg == NULL) return MFLC_ERR_ARG;
    if (cfg->renew > D1_RENEW_EVERY || cfg->max_ticks == 0u || cfg->v_min > cfg->v_max || cfg->capture_angle < 0 ||
        cfg->release_angle < cfg->capture_angle) {
        return MFLC_ERR_ARG;
    }
    c->cfg = *cfg;
    int rc = pd_init(&c->swing, &cfg->swing_pd);
    if (rc == MFLC_OK) rc = pd_init(&c->pole, &cfg->pole_pd);
    if (rc == MFLC_OK) rc = pd_init(&c->cart, &cfg->cart_pd);
    if (rc == MFLC_OK) rc = pd_init(&c->init, &cfg->init_pd);
    if (rc != MFLC_OK) return rc;
    d1_reset(c);
    return MFLC_OK;
}

/* Back to the start of an episode. */
void d1_reset(d1_ctrl_t *c)
{
    c->started = false;
    c->init_requested = false;
    c->x_target = c->cfg.x_home;
    c->x_at_decision = c->cfg.x_home;
    c->prev_omega = 0;
    d1_enter(c, D1_SWING);
}

/* Is a substitute-target renewal due by the configured rule? */
static bool d1_renewal_due(const d1_ctrl_t *c, const d1_sensors_t *s)
{
    if (c->need_decision) return true;
    if (c->ticks_since_decision >= c->cfg.max_ticks) return true;
    switch (c->cfg.renew) {
    case D1_RENEW_ON_REACH:
        return q16_abs(q16_sub(s->x, c->x_target)) <= c->cfg.reach_tol;
    case D1_RENEW_OMEGA_ZERO:
        return (c->prev_omega > 0 && s->omega <= 0) || (c->prev_omega < 0 && s->omega >= 0);
    default:
        return false;
    }
}

/* One tick of the D1 control function. */
int d1_step(d1_ctrl_t *c, const d1_sensors_t *s, q16_t *volts_out)
{
    if (c == NULL || s == NULL || volts_out == NULL) return MFLC_ERR_ARG;
    const d1_config_t *k = &c->cfg;
    q16_t th = q16_wrap_pi(s->theta);
    q16_t ath = q16_abs(th);
    uint8_t before = c->section;
    int flags = 0;

    /* section transitions, evaluated on this tick's sensors */
    if (c->init_requested && c->section != D1_INIT) {
        d1_enter(c, D1_INIT);
    } else if (c->section == D1_SWING && ath < k->capture_angle) {
        d1_enter(c, D1_INVERTED);
    } else if (c->section == D1_INVERTED &&
               (ath > k->release_angle || (k->inverted_hold_ticks != 0u && c->ticks_in_section >= k->inverted_hold_ticks))) {
        d1_enter(c, D1_INIT);
    } else if (c->section == D1_INIT && q16_abs(q16_sub(s->x, k->x_home)) <= k->home_tol &&
               q16_abs(s->v) <= k->home_v_tol && q16_abs(s->omega) <= k->home_omega_tol) {
        d1_enter(c, D1_SWING);
    }
    if (c->section == D1_SWING && d1_renewal_due(c, s)) {
        if (k->max_renewals != 0u && c->renewals >= k->max_renewals) {
            d1_enter(c, D1_INIT); /* seed 2.3.1.4: initialise after N knowledge renewals */
        } else {
            flags |= D1_FLAG_DECISION;
            c->renewals++;
            c->ticks_since_decision = 0u;
            c->x_at_decision = s->x;
            c->need_decision = false;
        }
    }

    int64_t u;
    switch (c->section) {
    case D1_SWING:
        u = pd_step(&c->swing, c->x_target, s->x, s->v);
        c->ticks_since_decision++;
        break;
    case D1_INVERTED:
        u = (int64_t)pd_step(&c->pole, 0, th, s->omega) + pd_step(&c->cart, c->x_target, s->x, s->v);
        break;
    default:
        u = (int64_t)pd_step(&c->init, k->x_home, s->x, s->v) - q16_mul(k->init_damp, s->omega);
        break;
    }
    *volts_out = q16_clamp(q16_sat32(u), k->v_min, k->v_max);

    if (c->started && c->section != before) flags |= D1_FLAG_SECTION_CHANGED;
    c->started = true;
    c->prev_omega = s->omega;
    c->ticks_in_section++;
    return (int)c->section | flags;
}

/* x_T = x_now + dx (eq. 2.1). */
void d1_set_dx(d1_ctrl_t *c, q16_t dx)
{
    c->x_target = q16_add(c->x_at_decision, dx);
}

/* Force initialisation from the next tick. */
void d1_request_init(d1_ctrl_t *c)
{
    c->init_requested = true;
}
