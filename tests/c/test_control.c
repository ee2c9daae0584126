/* test_control.c - D1 control laws, predicates and trial state machine (the twin of d1.py), D2 V_out budget switching and drone selector, D3 merge. */
#include <math.h>
#include <string.h>

#include "check.h"
#include "control.h"

#define DT Q16_RATIO(1, 100)

static pd_config_t pdc(q16_t kp, q16_t kd, q16_t lim)
{
    pd_config_t c = {kp, 0, kd, DT, q16_neg(lim), lim, PD_DERIV_RATE};
    return c;
}

/* The P8M8 numbers of experiments/d1_subject2_p8m8.toml in Q16.16 (as d1_params.py maps them). */
static d1_config_t d1_cfg(void)
{
    d1_config_t c;
    memset(&c, 0, sizeof c);
    c.x_axis = (disc_axis_t){Q16_INT(-1), Q16_INT(1), Q16_MILLI(200)};
    c.w_axis = (disc_axis_t){Q16_INT(-14), Q16_INT(14), Q16_INT(2)};
    c.dx_axis = (disc_axis_t){Q16_MILLI(-200), Q16_MILLI(200), Q16_MILLI(50)};
    c.v_limit = Q16_INT(24);
    c.swing_kp = Q16_INT(80);
    c.swing_kd = Q16_MILLI(7500);
    c.stab_k_theta = Q16_INT(52);
    c.stab_k_omega = Q16_MILLI(8400);
    c.stab_k_x = Q16_MILLI(15600);
    c.stab_k_xdot = Q16_MILLI(14500);
    c.init_kp = Q16_INT(20);
    c.init_kd = Q16_INT(4);
    c.init_att_w = Q16_MILLI(500);
    c.init_att = Q16_INT(4);
    c.capture_angle = Q16_MILLI(350);
    c.capture_omega = Q16_INT(4);
    c.over_speed_angle = Q16_MILLI(350);
    c.fall_angle = Q16_MILLI(800);
    c.transport_speed = Q16_MILLI(200);
    c.release_x = 0;
    c.x0 = 0;
    c.park_swing = Q16_MILLI(1400);
    c.w0 = Q16_MILLI(5970);
    c.done_x = Q16_MILLI(20);
    c.done_xdot = Q16_MILLI(50);
    c.done_swing = Q16_MILLI(50);
    c.done_omega = Q16_MILLI(300);
    c.renew_min_ticks = 20;
    c.renew_max_ticks = 150;
    c.hold_ticks = 300;
    c.trial_ticks = 2000;
    c.renewal_limit = 10;
    c.init_ticks = 3000;
    c.learn_min = Q16_INT(-1);
    c.learn_max = Q16_INT(1);
    c.cart_on = true;
    c.cart_min = Q16_MILLI(-800);
    c.cart_max = Q16_MILLI(800);
    c.n_boxes = 1;
    c.box[0] = (d1_box_t){Q16_MILLI(80), Q16_MILLI(300), Q16_MILLI(300), Q16_MILLI(600)};
    c.pole_length = Q16_MILLI(400);
    c.mode = D1_MODE_CONTINUOUS;
    return c;
}

static double q2d(q16_t q) { return (double)q / 65536.0; }
static q16_t d2q(double v) { return (q16_t)lround(v * 65536.0); }
static double satd(double v, double lim) { return v > lim ? lim : (v < -lim ? -lim : v); }

static uint64_t rs = 0x243F6A8885A308D3ull;
static double urand(double lo, double hi)
{
    rs ^= rs >> 12; rs ^= rs << 25; rs ^= rs >> 27;
    return lo + (hi - lo) * (double)((rs * 2685821657736338717ull) >> 11) / 9007199254740992.0;
}

/* The control laws against double arithmetic on the same quantised gains and inputs. */
static void test_d1_laws(void)
{
    d1_config_t k = d1_cfg();
    k.release_x = Q16_MILLI(-250); /* the park goal differs from x0 */
    double worst = 0;
    for (int i = 0; i < 20000; i++) {
        d1_sensors_t s = {d2q(urand(-1, 1)), d2q(urand(-3, 3)), d2q(urand(-3.1415, 3.1415)), d2q(urand(-15, 15))};
        q16_t xt = d2q(urand(-1.2, 1.2));
        double x = q2d(s.x), v = q2d(s.v), th = q2d(s.theta), w = q2d(s.omega);
        double lim = q2d(k.v_limit);
        double e1 = satd(q2d(k.swing_kp) * (q2d(xt) - x) - q2d(k.swing_kd) * v, lim);
        double e2 = satd(q2d(k.stab_k_theta) * th + q2d(k.stab_k_omega) * w + q2d(k.stab_k_x) * (x - q2d(xt)) +
                             q2d(k.stab_k_xdot) * v, lim);
        double cc = cos(M_PI - fabs(th)) - w * w / (2 * q2d(k.w0) * q2d(k.w0));
        double amp = cc <= -1 ? M_PI : acos(cc);
        if (fabs(amp - q2d(k.park_swing)) < 1e-3) continue; /* at the park threshold either goal is right */
        double goal = amp <= q2d(k.park_swing) ? q2d(k.x0) : q2d(k.release_x);
        CHECK_EQ(d1_swing_within(&k, s.theta, s.omega, k.park_swing), amp <= q2d(k.park_swing));
        double e3 = satd(q2d(k.init_kp) * (goal - x) - q2d(k.init_kd) * v + q2d(k.init_att_w) * w * cos(th) +
                             q2d(k.init_att) * sin(th), lim);
        double d1 = fabs(q2d(d1_swing_pd(&k, xt, s.x, s.v)) - e1);
        double d2 = fabs(q2d(d1_stabiliser(&k, xt, &s)) - e2);
        double d3 = fabs(q2d(d1_init_control(&k, &s)) - e3);
        if (d1 > worst) worst = d1;
        if (d2 > worst) worst = d2;
        if (d3 > worst) worst = d3;
    }
    /* one rounding of the exact sum (0.5 LSB); init_control also rounds omega cos (0.5 LSB * 0.5 V s/rad)
     * and carries the sin/cos error (<= 1 LSB * (4 V + 7.5 V)): < 16 LSB = 2.4e-4 V */
    CHECK(worst < 16.0 / 65536.0);
    CHECK_EQ(d1_swing_pd(&k, Q16_INT(1), 0, 0), Q16_INT(24)); /* saturated */
    CHECK_EQ(d1_swing_pd(&k, Q16_INT(-1), 0, 0), Q16_INT(-24));
}

static void test_d1_predicates(void)
{
    d1_config_t k = d1_cfg();
    CHECK(d1_in_capture_region(&k, Q16_MILLI(349), Q16_MILLI(3999)));
    CHECK(!d1_in_capture_region(&k, Q16_MILLI(350), 0));
    CHECK(!d1_in_capture_region(&k, 0, Q16_INT(-4)));
    CHECK(d1_is_over_speed(&k, Q16_MILLI(-100), Q16_INT(-4)));
    CHECK(!d1_is_over_speed(&k, Q16_MILLI(-100), Q16_MILLI(3999)));
    CHECK(d1_bottom_crossing(Q16_MILLI(3100), Q16_MILLI(-3100)));
    CHECK(d1_bottom_crossing(-Q16_PI, Q16_PI));                /* -pi stays negative: a crossing */
    CHECK(!d1_bottom_crossing(Q16_MILLI(100), Q16_MILLI(-100))); /* the top */
    CHECK(!d1_bottom_crossing(Q16_MILLI(3100), Q16_MILLI(3000)));
    CHECK(!d1_bottom_crossing(Q16_MILLI(3100), 0));
    CHECK_EQ(d1_swing_angle(Q16_PI), 0);
    CHECK_EQ(d1_swing_angle(0), Q16_PI);
    /* cart interval (open) */
    CHECK_EQ(d1_constraint_hit(&k, Q16_MILLI(799), Q16_PI), 0);
    CHECK_EQ(d1_constraint_hit(&k, Q16_MILLI(800), Q16_PI), D1_EV_CART);
    CHECK_EQ(d1_constraint_hit(&k, Q16_MILLI(-800), Q16_PI), D1_EV_CART);
    /* tip box [0.08, 0.3] x [0.3, 0.6]: upright at x = 0.1 -> tip (0.1, 0.4) inside */
    CHECK_EQ(d1_constraint_hit(&k, Q16_MILLI(100), 0), D1_EV_TIP);
    CHECK_EQ(d1_constraint_hit(&k, Q16_MILLI(0), 0), 0);           /* tip x 0 */
    CHECK_EQ(d1_constraint_hit(&k, Q16_MILLI(0), Q16_MILLI(500)), D1_EV_TIP); /* 0.4 sin .5 = .19, .4 cos .5 = .35 */
    CHECK_EQ(d1_constraint_hit(&k, Q16_MILLI(0), Q16_MILLI(900)), 0);         /* height .25 */
    k.cart_on = false;
    CHECK_EQ(d1_constraint_hit(&k, Q16_INT(5), Q16_PI), 0);
    CHECK(!d1_out_of_learning_range(&k, Q16_INT(1)));
    CHECK(d1_out_of_learning_range(&k, Q16_INT(1) + 1));
    CHECK(d1_out_of_learning_range(&k, Q16_INT(-1) - 1));
    d1_sensors_t s = {Q16_MILLI(19), Q16_MILLI(-49), Q16_MILLI(-3100), Q16_MILLI(299)}; /* swing 0.0416 */
    CHECK(d1_init_done(&k, &s));
    s.omega = Q16_MILLI(300);
    CHECK(!d1_init_done(&k, &s));
    d1_ctrl_t c;
    CHECK_EQ(d1_init(&c, &k), MFLC_OK);
    CHECK_EQ(d1_cluster(&c, 0, 0), 5u * 15u + 7u);
    CHECK_EQ(d1_cluster(&c, Q16_INT(-5), Q16_INT(-30)), 0u);
    CHECK_EQ(d1_cluster(&c, Q16_MILLI(990), Q16_INT(30)), 164u);
    CHECK_EQ(d1_cluster(&c, Q16_MILLI(-899), Q16_MILLI(1001)), 1u * 15u + 8u); /* nearest grid point */
}

/* select(): always action 8 (dx = +0.2), counting the calls and remembering the last state. */
typedef struct {
    unsigned calls;
    uint32_t last_state;
    uint32_t action;
} sel_ctx_t;

static uint32_t sel_fixed(void *ctx, uint32_t state)
{
    sel_ctx_t *sc = ctx;
    sc->calls++;
    sc->last_state = state;
    return sc->action;
}

static d1_sensors_t hanging(q16_t x, q16_t theta, q16_t omega)
{
    d1_sensors_t s = {x, 0, theta, omega};
    return s;
}

/* The trial state machine (run_trial / _hold / initialise) on scripted observations. */
static void test_d1_state_machine(void)
{
    d1_config_t k = d1_cfg();
    k.n_boxes = 0;
    k.renewal_limit = 3;
    d1_ctrl_t c;
    CHECK_EQ(d1_init(&c, &k), MFLC_OK);
    sel_ctx_t sc = {0, 0, 8};
    d1_tick_t t;
    q16_t u = 0;

    /* trial 1 starts on the first tick: decision on (0, 0), x_T = 0.2, swing_pd output */
    d1_sensors_t s = hanging(0, Q16_PI, 0);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.section, D1_SWING);
    CHECK_EQ(t.flags, D1_TICK_DECISION | D1_TICK_TRIAL_START);
    CHECK_EQ(t.n_records, 0);
    CHECK_EQ(sc.last_state, 5u * 15u + 7u);
    CHECK_EQ(u, d1_swing_pd(&k, c.x_target, 0, 0));
    CHECK_EQ(c.x_target, Q16_MILLI(200)); /* dx[8] = the axis maximum */

    /* a bottom crossing before renew_min_ticks does not renew; the max interval does (150 ticks) */
    s = hanging(0, Q16_MILLI(3100), Q16_INT(1));
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    s.theta = Q16_MILLI(-3100);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.flags, 0);
    for (int i = 3; i < 150; i++) {
        CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
        CHECK_EQ(t.flags, 0);
    }
    s.x = Q16_MILLI(100);
    unsigned calls0 = sc.calls;
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK); /* 150 ticks after the decision: renewal */
    CHECK_EQ(t.flags, 0);                         /* the decision in s' is pending: none this tick */
    CHECK_EQ(sc.calls, calls0);
    CHECK_EQ(u, d1_swing_pd(&k, Q16_MILLI(200), Q16_MILLI(100), 0)); /* still the old x_T this tick */
    CHECK_EQ(t.n_records, 1);
    CHECK_EQ(t.rec[0].state, 5u * 15u + 7u);
    CHECK_EQ(t.rec[0].action, 8);
    CHECK_EQ(t.rec[0].next_state, 6u * 15u + 8u); /* x 0.1 -> grid 0.2 (half-way goes up), omega 1 -> 2 */
    CHECK_EQ(t.rec[0].next_action, D1_PENDING_ACTION);
    CHECK_EQ(t.rec[0].reason, D1_REASON_RENEWAL);
    CHECK_EQ(t.rec[0].renewals, 2);
    CHECK_EQ(t.rec[0].events, 0);
    CHECK_EQ(t.rec[0].swing_max, Q16_PI - Q16_MILLI(3100));
    CHECK_EQ(t.rec[0].x_target, Q16_MILLI(200));
    CHECK_EQ(t.rec[0].trial, 1u);
    /* the next tick takes the decision: a' = select(s'), x_T = x at the renewal + dx[a'] (not this tick's x) */
    s.x = Q16_MILLI(120);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.flags, D1_TICK_DECISION);
    CHECK_EQ(t.n_records, 0);
    CHECK_EQ(sc.calls, calls0 + 1);
    CHECK_EQ(sc.last_state, 6u * 15u + 8u);
    CHECK_EQ(c.x_target, Q16_MILLI(100) + Q16_MILLI(200));
    CHECK_EQ(u, d1_swing_pd(&k, c.x_target, Q16_MILLI(120), 0));
    /* a crossing >= 20 ticks after the renewal renews; over speed is impossible here, so record it manually later */
    for (int i = 0; i < 18; i++) CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    s.theta = Q16_MILLI(3100);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.flags, 0); /* 20 ticks, crossing: the third renewal, its decision on the next tick */
    CHECK_EQ(t.rec[0].renewals, 3);
    CHECK_EQ(t.rec[0].next_action, D1_PENDING_ACTION);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.flags, D1_TICK_DECISION);
    /* the 4th renewal is due with renewals = 3 = limit: the trial ends (renewals), INIT on the same tick */
    for (int i = 0; i < 18; i++) CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    s.theta = Q16_MILLI(-3100);
    unsigned calls = sc.calls;
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(sc.calls, calls); /* no selection at the limit */
    CHECK_EQ(t.flags, D1_TICK_TRIAL_END);
    CHECK_EQ(t.section, D1_INIT);
    CHECK_EQ(t.n_records, 1);
    CHECK_EQ(t.rec[0].next_action, D1_NO_ACTION);
    CHECK_EQ(t.rec[0].events, D1_EV_END | D1_EV_RENEWALS);
    CHECK_EQ(t.rec[0].reason, D1_REASON_RENEWALS);
    CHECK_EQ(t.rec[0].section, D1_INIT);
    CHECK_EQ(u, d1_init_control(&k, &s)); /* not upright: init_control from the first init tick */

    /* INIT until init_done; then trial 2 starts on that very tick */
    for (int i = 0; i < 10; i++) {
        CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
        CHECK_EQ(t.section, D1_INIT);
    }
    s = hanging(Q16_MILLI(10), Q16_MILLI(3120), Q16_MILLI(100));
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.section, D1_SWING);
    CHECK_EQ(t.flags, D1_TICK_DECISION | D1_TICK_TRIAL_START);
    CHECK_EQ(c.trial, 2u);
    CHECK_EQ(u, d1_swing_pd(&k, c.x_target, s.x, s.v));

    /* capture -> hold (stabiliser about the last x_T) -> success after hold_ticks outputs -> upright INIT */
    s = hanging(0, Q16_MILLI(300), Q16_INT(1));
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.section, D1_INVERTED);
    CHECK_EQ(u, d1_stabiliser(&k, c.x_target, &s));
    s = hanging(Q16_MILLI(200), Q16_MILLI(10), 0);
    for (int i = 1; i < 300; i++) {
        CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
        CHECK_EQ(t.section, D1_INVERTED);
    }
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK); /* 300 outputs done */
    CHECK_EQ(t.flags, D1_TICK_TRIAL_END);
    CHECK_EQ(t.rec[0].events, D1_EV_END | D1_EV_SUCCESS);
    CHECK_EQ(t.rec[0].reason, D1_REASON_INVERTED);
    CHECK_EQ(t.section, D1_INIT);
    CHECK(c.upright);
    /* transport: the reference moves 2 mm per tick toward release_x = 0 (x_ref starts at x = 0.2) */
    CHECK_EQ(u, d1_stabiliser(&k, Q16_MILLI(198), &s));
    for (int i = 0; i < 99; i++) CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK(q16_abs(q16_sub(q16_sat32((c.x_ref + 32768) >> 16), 0)) <= 2); /* reference at 0 after 100 ticks */
    CHECK(c.upright); /* the cart is still at 0.2 */
    s.x = Q16_MILLI(10);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK(!c.upright); /* released: cart within done_x of release_x, reference there */
    CHECK_EQ(t.section, D1_INIT);

    /* init timeout: 3000 outputs without init_done -> WAIT, operator reset */
    s = hanging(Q16_MILLI(500), Q16_MILLI(2000), Q16_INT(3));
    int timeout_at = -1;
    for (int i = 0; i < 3100 && timeout_at < 0; i++) {
        CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
        if (t.flags & D1_TICK_INIT_TIMEOUT) timeout_at = i;
    }
    CHECK_EQ(timeout_at, 3000 - 101 - 1 + 1);
    CHECK_EQ(t.section, D1_WAIT);
    CHECK_EQ(u, 0);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.flags, D1_TICK_WAITING);
    d1_start(&c); /* EPISODE start */
    s = hanging(0, Q16_PI, 0);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.flags, D1_TICK_DECISION | D1_TICK_TRIAL_START);
    CHECK_EQ(c.trial, 3u);

    /* constraint in the swing: cart at 0.8 -> terminal (cart), INIT */
    s.x = Q16_MILLI(800);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.rec[0].events, D1_EV_END | D1_EV_CART);
    CHECK_EQ(t.rec[0].reason, D1_REASON_CONSTRAINT);
    CHECK_EQ(t.rec[0].next_state, 9u * 15u + 7u);
    CHECK_EQ(t.section, D1_INIT);
}

/* Episodes mode, hold failures, over speed, the time limit and aborts. */
/* The substitute-target guard: x_T = x + dx clipped into [target_min, target_max] at the trial's first decision
 * and at every renewal, reported as such in the records; off, x_T may lie beyond the cart interval. */
static void test_d1_target_guard(void)
{
    d1_config_t k = d1_cfg();
    k.n_boxes = 0;
    k.learn_min = Q16_INT(-2);
    k.learn_max = Q16_INT(2);
    k.cart_min = Q16_INT(-2);
    k.cart_max = Q16_INT(2);
    k.target_on = true;
    k.target_min = Q16_MILLI(-300);
    k.target_max = Q16_MILLI(250);
    d1_ctrl_t c;
    CHECK_EQ(d1_init(&c, &k), MFLC_OK);
    sel_ctx_t sc = {0, 0, 8}; /* always dx = +0.2 */
    d1_tick_t t;
    q16_t u = 0;
    d1_sensors_t s = hanging(Q16_MILLI(100), Q16_PI, 0);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.flags, D1_TICK_DECISION | D1_TICK_TRIAL_START);
    CHECK_EQ(c.x_target, Q16_MILLI(250));          /* 0.1 + 0.2 = 0.3, clipped to 0.25 */
    CHECK_EQ(u, d1_swing_pd(&k, Q16_MILLI(250), Q16_MILLI(100), 0));
    s = hanging(Q16_MILLI(40), Q16_PI, 0);          /* the next renewal (max interval) at x = 0.04 */
    for (int i = 1; i < 150; i++) CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.n_records, 1);
    CHECK_EQ(t.rec[0].x_target, Q16_MILLI(250));   /* the closed decision's clipped target */
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.flags, D1_TICK_DECISION);            /* its decision: 0.04 + 0.2 = 0.24, inside: unchanged */
    CHECK_EQ(c.x_target, Q16_MILLI(40) + Q16_MILLI(200));
    sc.action = 0;                                  /* dx = -0.2 from x = -0.2: -0.4, clipped to -0.3 */
    s = hanging(Q16_MILLI(-200), Q16_PI, 0);
    for (int i = 2; i < 150; i++) CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.n_records, 1);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.flags, D1_TICK_DECISION);
    CHECK_EQ(c.x_target, Q16_MILLI(-300));

    k.target_on = false;                            /* off: the bare eq. 2.1 target */
    CHECK_EQ(d1_init(&c, &k), MFLC_OK);
    sc.action = 8;
    s = hanging(Q16_MILLI(700), Q16_PI, 0);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(c.x_target, Q16_MILLI(900));
}

static void test_d1_episodes_and_failures(void)
{
    d1_config_t k = d1_cfg();
    k.mode = D1_MODE_EPISODES;
    k.renewal_limit = 0;
    k.trial_ticks = 400;
    k.n_boxes = 0;
    d1_ctrl_t c;
    CHECK_EQ(d1_init(&c, &k), MFLC_OK);
    sel_ctx_t sc = {0, 0, 0};
    d1_tick_t t;
    q16_t u = 0;
    d1_sensors_t s = hanging(0, Q16_PI, 0);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(c.x_target, Q16_MILLI(-200));
    /* over speed near the top, then a renewal record carries bit7 */
    s = hanging(0, Q16_MILLI(300), Q16_INT(6));
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.section, D1_SWING);
    CHECK(c.over_speed);
    s = hanging(0, Q16_MILLI(3000), Q16_INT(6));
    for (int i = 2; i < 150; i++) CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.n_records, 1);
    CHECK_EQ(t.rec[0].events, D1_EV_OVER_SPEED);
    CHECK_EQ(t.rec[0].swing_max, Q16_PI - Q16_MILLI(300));
    CHECK(!c.over_speed);
    /* no renewal limit; the time limit at 400 ticks ends the trial and the firmware waits */
    int end_at = -1;
    for (int i = 151; i <= 400 && end_at < 0; i++) {
        CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
        if (t.flags & D1_TICK_TRIAL_END) end_at = i;
    }
    CHECK_EQ(end_at, 400);
    CHECK_EQ(t.n_records, 1); /* renewals at 150 and 300 ticks; 400 is only the time limit */
    CHECK_EQ(t.rec[0].reason, D1_REASON_TIME);
    CHECK_EQ(t.rec[0].events, D1_EV_END);
    CHECK_EQ(t.rec[0].renewals, 3);
    CHECK_EQ(t.section, D1_WAIT);
    CHECK_EQ(t.flags & D1_TICK_WAITING, D1_TICK_WAITING);
    CHECK_EQ(u, 0);

    /* a fall during the hold */
    d1_start(&c);
    s = hanging(0, Q16_PI, 0);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    s = hanging(0, Q16_MILLI(300), Q16_INT(2));
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.section, D1_INVERTED);
    s.theta = Q16_MILLI(801);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.rec[0].reason, D1_REASON_FELL);
    CHECK_EQ(t.rec[0].events, D1_EV_END);
    CHECK_EQ(t.section, D1_WAIT);

    /* learning range: x beyond 1 m in the swing (no cart interval) */
    k.cart_on = false;
    CHECK_EQ(d1_init(&c, &k), MFLC_OK);
    s = hanging(0, Q16_PI, 0);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    s.x = Q16_MILLI(1001);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    CHECK_EQ(t.rec[0].events, D1_EV_END | D1_EV_RANGE);
    CHECK_EQ(t.rec[0].reason, D1_REASON_RANGE);

    /* abort by the host (EPISODE initialise: tip), continuous mode -> INIT */
    k.mode = D1_MODE_CONTINUOUS;
    CHECK_EQ(d1_init(&c, &k), MFLC_OK);
    s = hanging(0, Q16_PI, 0);
    CHECK_EQ(d1_step(&c, &s, sel_fixed, &sc, &u, &t), MFLC_OK);
    d1_record_t r;
    CHECK_EQ(d1_abort(&c, &s, D1_EV_TIP, D1_REASON_CONSTRAINT, true, &r), 1);
    CHECK_EQ(r.events, D1_EV_END | D1_EV_TIP);
    CHECK_EQ(r.section, D1_INIT);
    CHECK_EQ(c.section, D1_INIT);
    CHECK_EQ(d1_abort(&c, &s, 0, D1_REASON_TIME, false, &r), 0);
    CHECK_EQ(c.section, D1_WAIT);

    /* invalid configurations */
    CHECK_EQ(d1_step(NULL, &s, sel_fixed, &sc, &u, &t), MFLC_ERR_ARG);
    d1_config_t bad = d1_cfg();
    bad.renew_max_ticks = 0;
    CHECK_EQ(d1_init(&c, &bad), MFLC_ERR_ARG);
    bad = d1_cfg();
    bad.x_axis.step = 0;
    CHECK_EQ(d1_init(&c, &bad), MFLC_ERR_ARG);
    bad = d1_cfg();
    bad.mode = 7;
    CHECK_EQ(d1_init(&c, &bad), MFLC_ERR_ARG);
}

/* Lean PD kp = 100 V/rad, pole held at theta = 0: V = 100 * theta_T per sample. */
static void test_d2_lean_budget(void)
{
    d2_lean_t c;
    d2_lean_config_t cfg = {pdc(Q16_INT(100), 0, Q16_INT(24)), D2_HOLD_LEAN, {0, 0, 0, 0}, 0};
    CHECK_EQ(d2_lean_init(&c, &cfg), MFLC_OK);
    d1_sensors_t s = {0, 0, 0, 0};
    q16_t u = 1;
    CHECK_EQ(d2_lean_step(&c, &s, &u), D2_IDLE);
    CHECK_EQ(u, 0);
    /* accelerate at 0.05 rad until sum|V| >= 20 V (5 V/sample: 4 samples), then decelerate at -0.1 rad
     * until 30 V (10 V/sample: 3 samples), then hold theta_T = 0 */
    CHECK_EQ(d2_lean_start(&c, Q16_MILLI(50), Q16_INT(20), Q16_MILLI(-100), Q16_INT(30)), MFLC_OK);
    int phases[10];
    q16_t volts[10];
    for (int k = 0; k < 10; k++) phases[k] = d2_lean_step(&c, &s, &volts[k]);
    for (int k = 0; k < 4; k++) {
        CHECK_EQ(phases[k], D2_ACCEL);
        CHECK_EQ(volts[k], 327700); /* 100 * 3277 LSB = 5.0003 V */
    }
    for (int k = 4; k < 7; k++) {
        CHECK_EQ(phases[k], D2_DECEL);
        CHECK_EQ(volts[k], -655400);
    }
    for (int k = 7; k < 10; k++) {
        CHECK_EQ(phases[k], D2_HOLD);
        CHECK_EQ(volts[k], 0);
    }
    /* a zero acceleration budget goes straight to deceleration; a negative one is refused */
    CHECK_EQ(d2_lean_start(&c, Q16_MILLI(50), 0, Q16_MILLI(-50), Q16_INT(5)), MFLC_OK);
    CHECK_EQ(d2_lean_step(&c, &s, &u), D2_DECEL);
    CHECK_EQ(d2_lean_step(&c, &s, &u), D2_HOLD); /* the first DECEL sample, 5.0003 V, spent the 5 V budget */
    CHECK_EQ(d2_lean_start(&c, 0, Q16_INT(-1), 0, 0), MFLC_ERR_RANGE);
    d2_lean_reset(&c);
    CHECK_EQ(d2_lean_step(&c, &s, &u), D2_IDLE);
}

/* HOLD with the stabiliser: while |v| > 0.05 m/s the cart brakes (no position term); x_hold is latched at the
 * first tick with |v| <= 0.05 m/s; then V = k . (theta, omega, x - x_hold, v), saturated to the lean PD's range.
 * Gains 50 V/rad, 10 V s/rad, 20 V/m, 15 V s/m. */
static void test_d2_lean_hold_stabilise(void)
{
    d2_lean_t c;
    d2_lean_config_t cfg = {pdc(Q16_INT(100), 0, Q16_INT(24)), D2_HOLD_STABILISE,
                            {Q16_INT(50), Q16_INT(10), Q16_INT(20), Q16_INT(15)}, Q16_MILLI(50)};
    CHECK_EQ(d2_lean_init(&c, &cfg), MFLC_OK);
    d1_sensors_t s = {Q16_MILLI(300), Q16_MILLI(200), 0, 0}; /* x 0.3 m, v 0.2 m/s: still braking */
    q16_t u = 0;
    CHECK_EQ(d2_lean_start(&c, 0, 0, 0, 0), MFLC_OK);        /* both budgets 0: HOLD at once */
    CHECK_EQ(d2_lean_step(&c, &s, &u), D2_HOLD);
    CHECK(!c.hold_latched);
    CHECK_EQ(u, q16_mul(Q16_INT(15), Q16_MILLI(200)));        /* only the velocity term: 3 V */
    s.x = Q16_MILLI(320);
    s.v = Q16_MILLI(50);                                      /* slow enough: the hold position is taken */
    CHECK_EQ(d2_lean_step(&c, &s, &u), D2_HOLD);
    CHECK(c.hold_latched);
    CHECK_EQ(c.x_hold, Q16_MILLI(320));
    CHECK_EQ(u, q16_mul(Q16_INT(15), Q16_MILLI(50)));         /* x - x_hold = 0 on the latching tick */
    s.x = Q16_MILLI(370);
    s.v = Q16_MILLI(200);
    s.theta = Q16_MILLI(10);
    CHECK_EQ(d2_lean_step(&c, &s, &u), D2_HOLD);
    /* 50*0.01 + 20*0.05 + 15*0.2 = 4.5 V, within 0.5 LSB x (50 + 20 + 15) = 43 LSB: each Q16.16 milli
     * constant is rounded by up to half an LSB and multiplied by its gain (here 4.49974 V) */
    CHECK(u > Q16_MILLI(4500) - 43 && u < Q16_MILLI(4500) + 43);
    CHECK_EQ(c.x_hold, Q16_MILLI(320));                        /* latched once */
    s.v = Q16_INT(10);
    CHECK_EQ(d2_lean_step(&c, &s, &u), D2_HOLD);
    CHECK_EQ(u, Q16_INT(24));                                  /* saturated */
    CHECK(c.pd.saturated);
    /* a new operation takes a new hold position */
    CHECK_EQ(d2_lean_start(&c, 0, 0, 0, 0), MFLC_OK);
    CHECK(!c.hold_latched);
    s.x = Q16_MILLI(-100);
    s.v = 0;
    s.theta = 0;
    CHECK_EQ(d2_lean_step(&c, &s, &u), D2_HOLD);
    CHECK_EQ(c.x_hold, Q16_MILLI(-100));
    CHECK_EQ(u, 0);
    cfg.hold_mode = 2;
    CHECK_EQ(d2_lean_init(&c, &cfg), MFLC_ERR_ARG);
}

static void test_d2_drone(void)
{
    d2_drone_t c;
    d2_drone_config_t cfg = {pdc(Q16_MILLI(200), Q16_MILLI(100), Q16_INT(1)), pdc(Q16_MILLI(-200), Q16_MILLI(-100), Q16_INT(1)),
                             Q16_INT(1), 100, Q16_MILLI(250), 0, false};
    CHECK_EQ(d2_drone_init(&c, &cfg, Q16_INT(4), Q16_INT(6)), MFLC_OK);
    d2_drone_sensors_t s = {0, 0, Q16_INT(1), 0, 0, 0};
    d2_attitude_t a;
    CHECK_EQ(d2_drone_step(&c, &s, &a), D2_DRONE_LEARNED | D2_DRONE_FLAG_DECISION);
    d2_drone_set_targets(&c, Q16_MILLI(100), Q16_MILLI(-200), Q16_MILLI(300));
    int decisions = 0, first = -1;
    for (int k = 1; k <= 150; k++) {
        int r = d2_drone_step(&c, &s, &a);
        if (r & D2_DRONE_FLAG_DECISION) {
            decisions++;
            if (first < 0) first = k;
        }
    }
    CHECK_EQ(first, 100); /* renewed every 100 ticks = 1 s */
    CHECK_EQ(decisions, 1);
    CHECK_EQ(a.roll, Q16_MILLI(100));
    CHECK_EQ(a.pitch, Q16_MILLI(-200));
    CHECK_EQ(a.yaw, Q16_MILLI(250)); /* clamped to max_angle */
    /* within 1 m of the goal: PD */
    s.x = Q16_MILLI(4500);
    s.y = Q16_MILLI(6500);
    int r = d2_drone_step(&c, &s, &a);
    CHECK_EQ(r, D2_DRONE_PD);
    CHECK_EQ(a.pitch, q16_mul(Q16_MILLI(200), Q16_MILLI(-500)));
    CHECK_EQ(a.roll, q16_mul(Q16_MILLI(-200), Q16_MILLI(-500)));
    CHECK_EQ(a.yaw, 0);
    s.x = Q16_INT(4) + Q16_MILLI(999); /* 0.999 m: still PD */
    s.y = Q16_INT(6);
    CHECK_EQ(d2_drone_step(&c, &s, &a), D2_DRONE_PD);
    s.x = Q16_INT(5) + 1;              /* just outside: decide at once */
    CHECK_EQ(d2_drone_step(&c, &s, &a), D2_DRONE_LEARNED | D2_DRONE_FLAG_DECISION);
    s.x = Q16_INT(-30000);             /* extreme distance: no overflow */
    s.y = Q16_INT(30000);
    CHECK_EQ(d2_drone_step(&c, &s, &a) & D2_DRONE_MODE_MASK, D2_DRONE_LEARNED);
    /* pd_latch: once captured the PD keeps the vehicle, also outside the circle, until the reset */
    cfg.pd_latch = true;
    CHECK_EQ(d2_drone_init(&c, &cfg, Q16_INT(4), Q16_INT(6)), MFLC_OK);
    s.x = 0;
    s.y = 0;
    CHECK_EQ(d2_drone_step(&c, &s, &a), D2_DRONE_LEARNED | D2_DRONE_FLAG_DECISION); /* not captured yet */
    s.x = Q16_INT(4);
    s.y = Q16_INT(6);
    CHECK_EQ(d2_drone_step(&c, &s, &a), D2_DRONE_PD);
    s.x = Q16_INT(6);                  /* overshoot 2 m beyond the circle: still the PD, towards the goal */
    CHECK_EQ(d2_drone_step(&c, &s, &a), D2_DRONE_PD);
    CHECK_EQ(a.pitch, Q16_MILLI(-250)); /* 0.2 rad/m x -2 m, clamped to max_angle */
    d2_drone_reset(&c);                /* a new episode: learned control again */
    CHECK_EQ(d2_drone_step(&c, &s, &a), D2_DRONE_LEARNED | D2_DRONE_FLAG_DECISION);
}

/* One decision from three knowledges (greedy): rows pick indices 7, 2, 5 -> 0.10, -0.15, 0.0 rad. */
static void test_d2_drone_decide(void)
{
    d2_drone_t c;
    d2_drone_config_t cfg = {pdc(Q16_MILLI(200), 0, Q16_INT(1)), pdc(Q16_MILLI(200), 0, Q16_INT(1)), Q16_INT(1), 100,
                             Q16_MILLI(250), 0, false};
    CHECK_EQ(d2_drone_init(&c, &cfg, 0, 0), MFLC_OK);
    policy_t p;
    policy_config_t pc = {POLICY_GREEDY, 0, 1, 1u, 1u};
    CHECK_EQ(policy_init(&p, &pc), MFLC_OK);
    const disc_axis_t ang = {Q16_MILLI(-250), Q16_MILLI(250), Q16_MILLI(50)};
    int16_t qr[11] = {0}, qp[11] = {0}, qy[11] = {0};
    qr[7] = 100;
    qp[2] = 5;
    qp[9] = 5; /* tie: lowest index */
    qy[5] = 1;
    const int16_t *rows[3] = {qr, qp, qy};
    uint32_t acts[3];
    CHECK_EQ(d2_drone_decide(&c, &p, rows, 11, &ang, acts), MFLC_OK);
    CHECK_EQ(acts[0], 7);
    CHECK_EQ(acts[1], 2);
    CHECK_EQ(acts[2], 5);
    /* centre-out order: action 7 -> grid point 1 (-0.2), 2 -> 6 (+0.05), 5 -> 2 (-0.15) */
    CHECK_EQ(c.learned.roll, Q16_MILLI(-250) + 1 * Q16_MILLI(50));
    CHECK_EQ(c.learned.pitch, Q16_MILLI(-250) + 6 * Q16_MILLI(50));
    CHECK_EQ(c.learned.yaw, Q16_MILLI(-250) + 2 * Q16_MILLI(50));
    /* an unvisited state (every value equal) flies level on all three axes */
    const int16_t zero[11] = {0};
    const int16_t *level[3] = {zero, zero, zero};
    CHECK_EQ(d2_drone_decide(&c, &p, level, 11, &ang, acts), MFLC_OK);
    CHECK_EQ(acts[0], 0);
    const q16_t mid = Q16_MILLI(-250) + 5 * Q16_MILLI(50); /* grid point 5: 1 LSB, the Q16.16 grid's zero */
    CHECK_EQ(c.learned.roll, mid);
    CHECK_EQ(c.learned.pitch, mid);
    CHECK_EQ(c.learned.yaw, mid);
    const disc_axis_t narrow = {Q16_MILLI(-100), Q16_MILLI(100), Q16_MILLI(50)}; /* 5 points: action 2 (point 6) has no angle */
    CHECK_EQ(d2_drone_decide(&c, &p, rows, 11, &narrow, acts), MFLC_ERR_RANGE);
    CHECK_EQ(d2_drone_decide(&c, &p, rows, 11, NULL, acts), MFLC_ERR_ARG);
}

/* eq. 4.7-4.9 with Q in [0, 1] as Q3.12 (1.0 = 4096). */
static void test_d3_merge(void)
{
    const int16_t q1[4] = {3686, 819, 2458, 2458};  /* 0.9 0.2 0.6 0.6 goal knowledge */
    const int16_t q2[4] = {2048, 3277, 2458, 2867}; /* 0.5 0.8 0.6 0.7 obstacle knowledge */
    const int16_t *rows[2] = {q1, q2};
    uint32_t a = 99, k = 99;
    int16_t qa[4];
    uint8_t ks[4];
    CHECK_EQ(d3_merge(rows, 2, 4, 0, &a, &k, qa, ks), MFLC_OK);
    /* Q_All = {0.5, 0.2, 0.6, 0.6}, K = {2, 1, 1 (tie: lowest), 1} (0-based {1, 0, 0, 0}) */
    CHECK_EQ(qa[0], 2048);
    CHECK_EQ(qa[1], 819);
    CHECK_EQ(qa[2], 2458);
    CHECK_EQ(qa[3], 2458);
    CHECK_EQ(ks[0], 1);
    CHECK_EQ(ks[1], 0);
    CHECK_EQ(ks[2], 0);
    CHECK_EQ(ks[3], 0);
    CHECK_EQ(a, 2); /* best Q_All 0.6 at actions 2 and 3: lowest */
    CHECK_EQ(k, 0); /* only the goal agent is updated */
    /* the obstacle agent vetoes action 0 where it is pessimistic */
    const int16_t g[3] = {4000, 3000, 100};
    const int16_t o[3] = {200, 2500, 4000};
    const int16_t *r2[2] = {g, o};
    CHECK_EQ(d3_merge(r2, 2, 3, 0, &a, &k, NULL, NULL), MFLC_OK);
    CHECK_EQ(a, 1);
    CHECK_EQ(k, 1);
    /* three agents */
    const int16_t h[3] = {4096, 1000, 4096};
    const int16_t *r3[3] = {g, o, h};
    CHECK_EQ(d3_merge(r3, 3, 3, 0, &a, &k, NULL, NULL), MFLC_OK);
    CHECK_EQ(a, 1); /* Q_All = {200, 1000, 100}, K = {1, 2, 0} */
    CHECK_EQ(k, 2);
    /* one agent: plain greedy */
    CHECK_EQ(d3_merge(r3, 1, 3, 0, &a, &k, NULL, NULL), MFLC_OK);
    CHECK_EQ(a, 0);
    CHECK_EQ(k, 0);
    CHECK_EQ(d3_merge(r3, 0, 3, 0, &a, &k, NULL, NULL), MFLC_ERR_ARG);
    CHECK_EQ(d3_merge(r3, 3, 0, 0, &a, &k, NULL, NULL), MFLC_ERR_ARG);
    const int16_t *rn[2] = {g, NULL};
    CHECK_EQ(d3_merge(rn, 2, 3, 0, &a, &k, NULL, NULL), MFLC_ERR_ARG);
}

/* The mirrored merge: 3 rotations (major) x 2 travels; entry e of the outputs is action d3_mirror(e). */
static void test_d3_merge_mirrored(void)
{
    /* d3_mirror: rotation reversed, travel kept, its own inverse; n_minor 0 is the identity */
    const uint32_t want[6] = {4, 5, 2, 3, 0, 1};
    for (uint32_t e = 0; e < 6u; e++) {
        CHECK_EQ(d3_mirror(e, 6, 2), want[e]);
        CHECK_EQ(d3_mirror(d3_mirror(e, 6, 2), 6, 2), e);
        CHECK_EQ(d3_mirror(e, 6, 0), e);
    }
    /* a row of equal values (the obstacle agent at contact): the plain merge's tie goes to action 0 (the first
     * rotation), the mirrored merge's to the mirror image of action 0 (the last rotation, the same travel) */
    const int16_t z[6] = {0, 0, 0, 0, 0, 0};
    const int16_t g[6] = {100, 200, 300, 400, 500, 600};
    const int16_t *rows[2] = {g, z};
    uint32_t a = 99, k = 99;
    int16_t qa[6];
    uint8_t ks[6];
    CHECK_EQ(d3_merge(rows, 2, 6, 0, &a, &k, qa, ks), MFLC_OK);
    CHECK_EQ(a, 0);
    CHECK_EQ(d3_merge(rows, 2, 6, 2, &a, &k, qa, ks), MFLC_OK);
    CHECK_EQ(d3_mirror(a, 6, 2), 4);
    CHECK_EQ(k, 1);
    /* outputs in the mirrored order: entry e holds action d3_mirror(e)'s min and source */
    const int16_t o[6] = {4096, 4096, 50, 4096, 4096, 4096};
    const int16_t *r2[2] = {g, o};
    CHECK_EQ(d3_merge(r2, 2, 6, 2, &a, &k, qa, ks), MFLC_OK);
    for (uint32_t e = 0; e < 6u; e++) {
        uint32_t m = d3_mirror(e, 6, 2);
        CHECK_EQ(qa[e], g[m] < o[m] ? g[m] : o[m]);
        CHECK_EQ(ks[e], o[m] < g[m] ? 1 : 0);
    }
    CHECK_EQ(d3_mirror(a, 6, 2), 5); /* the best action is 5 (600) in either order */
    CHECK_EQ(k, 0);
    CHECK_EQ(d3_merge(r2, 2, 6, 4, &a, &k, NULL, NULL), MFLC_ERR_ARG); /* 6 actions are no grid of 4 */
}

int main(void)
{
    RUN_TEST(test_d1_laws);
    RUN_TEST(test_d1_predicates);
    RUN_TEST(test_d1_state_machine);
    RUN_TEST(test_d1_target_guard);
    RUN_TEST(test_d1_episodes_and_failures);
    RUN_TEST(test_d2_lean_budget);
    RUN_TEST(test_d2_lean_hold_stabilise);
    RUN_TEST(test_d2_drone);
    RUN_TEST(test_d2_drone_decide);
    RUN_TEST(test_d3_merge);
    RUN_TEST(test_d3_merge_mirrored);
    return CHECK_DONE();
}
