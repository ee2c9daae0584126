/* test_control.c - D1 sections and eq. 2.1 targets, D2 V_out budget switching and drone selector, D3 merge. */
#include "check.h"
#include "control.h"

#define DT Q16_RATIO(1, 100)

static pd_config_t pdc(q16_t kp, q16_t kd, q16_t lim)
{
    pd_config_t c = {kp, 0, kd, DT, q16_neg(lim), lim, PD_DERIV_RATE};
    return c;
}

static d1_config_t d1_cfg(void)
{
    d1_config_t c;
    c.swing_pd = pdc(Q16_INT(50), Q16_INT(5), Q16_INT(100));
    c.pole_pd = pdc(Q16_INT(-40), Q16_INT(-4), Q16_INT(100));
    c.cart_pd = pdc(Q16_INT(-2), Q16_INT(-3), Q16_INT(100));
    c.init_pd = pdc(Q16_INT(20), Q16_INT(10), Q16_INT(100));
    c.init_damp = Q16_INT(1);
    c.capture_angle = Q16_MILLI(300);
    c.release_angle = Q16_MILLI(600);
    c.inverted_hold_ticks = 300; /* 3 s */
    c.max_renewals = 10;
    c.x_home = 0;
    c.home_tol = Q16_MILLI(20);
    c.home_v_tol = Q16_MILLI(50);
    c.home_omega_tol = Q16_MILLI(200);
    c.renew = D1_RENEW_ON_REACH;
    c.reach_tol = Q16_MILLI(20);
    c.max_ticks = 50;
    c.v_min = Q16_INT(-12);
    c.v_max = Q16_INT(12);
    return c;
}

static d1_sensors_t hanging(q16_t x) { d1_sensors_t s = {x, 0, Q16_PI, 0}; return s; }

static void test_d1_substitute_target(void)
{
    d1_ctrl_t c;
    d1_config_t cfg = d1_cfg();
    CHECK_EQ(d1_init(&c, &cfg), MFLC_OK);
    q16_t u = 1;
    d1_sensors_t s = hanging(0);
    int r = d1_step(&c, &s, &u);
    CHECK_EQ(r, D1_SWING | D1_FLAG_DECISION); /* the first swing tick asks for a target */
    CHECK_EQ(u, 0);                            /* x_T = x_home = x: nothing to do yet */
    d1_set_dx(&c, Q16_MILLI(100));             /* x_T = 0 + 0.1 (eq. 2.1) */
    CHECK_EQ(c.x_target, Q16_MILLI(100));
    r = d1_step(&c, &s, &u);
    CHECK_EQ(r, D1_SWING);
    CHECK_EQ(u, 327700); /* 50 V/m * 6554 LSB (0.1 m) = 327700 LSB: the PD pushes toward x_T */
    s.x = Q16_MILLI(95);         /* within reach_tol of x_T: renew */
    r = d1_step(&c, &s, &u);
    CHECK_EQ(r, D1_SWING | D1_FLAG_DECISION);
    d1_set_dx(&c, Q16_MILLI(-200));
    CHECK_EQ(c.x_target, Q16_MILLI(95) + Q16_MILLI(-200)); /* x_T = x_now + dx */
    /* without reaching it, the decision comes back after exactly max_ticks */
    int decided_at = -1;
    for (int k = 1; k <= 60 && decided_at < 0; k++) {
        if (d1_step(&c, &s, &u) & D1_FLAG_DECISION) decided_at = k;
    }
    CHECK_EQ(decided_at, 50);
    CHECK_EQ(c.renewals, 3);
    /* saturation: a far target clips the output to v_min/v_max */
    d1_set_dx(&c, Q16_INT(2));
    CHECK_EQ(d1_step(&c, &s, &u), D1_SWING);
    CHECK_EQ(u, Q16_INT(12));
}

static void test_d1_renewal_limit_and_init(void)
{
    d1_ctrl_t c;
    d1_config_t cfg = d1_cfg();
    CHECK_EQ(d1_init(&c, &cfg), MFLC_OK);
    d1_sensors_t s = hanging(0);
    q16_t u;
    int decisions = 0, r = 0;
    /* target always "reached" (dx = 0): every tick is a decision until max_renewals */
    for (int k = 0; k < 10; k++) {
        r = d1_step(&c, &s, &u);
        decisions += (r & D1_FLAG_DECISION) != 0;
        d1_set_dx(&c, 0);
    }
    CHECK_EQ(decisions, 10);
    r = d1_step(&c, &s, &u); /* the 11th renewal is due: initialise instead (seed 2.3.1.4) */
    CHECK_EQ(r, D1_INIT | D1_FLAG_SECTION_CHANGED);
    /* INIT drives home; attenuation opposes omega */
    s.x = Q16_MILLI(300);
    s.omega = Q16_INT(2);
    r = d1_step(&c, &s, &u);
    CHECK_EQ(r, D1_INIT);
    CHECK_EQ(u, 20 * -19661 - Q16_INT(2)); /* 20 V/m * (-0.3 m = -19661 LSB) - 1 V/(rad/s) * 2 rad/s */
    /* settled at home: back to SWING with a fresh decision */
    s = hanging(0);
    r = d1_step(&c, &s, &u);
    CHECK_EQ(r, D1_SWING | D1_FLAG_SECTION_CHANGED | D1_FLAG_DECISION);
    CHECK_EQ(c.renewals, 1);
    /* a constraint encounter reported by the app */
    d1_request_init(&c);
    s.x = Q16_MILLI(500);
    r = d1_step(&c, &s, &u);
    CHECK_EQ(r, D1_INIT | D1_FLAG_SECTION_CHANGED);
}

static void test_d1_inverted_section(void)
{
    d1_ctrl_t c;
    d1_config_t cfg = d1_cfg();
    CHECK_EQ(d1_init(&c, &cfg), MFLC_OK);
    q16_t u;
    d1_sensors_t s = hanging(0);
    CHECK_EQ(d1_step(&c, &s, &u), D1_SWING | D1_FLAG_DECISION);
    d1_set_dx(&c, Q16_MILLI(50));
    /* swing up arrives near upright: theta = 2 pi + 0.2 wraps to 0.2 < capture 0.3 */
    s.theta = Q16_TWO_PI + Q16_MILLI(200);
    s.x = Q16_MILLI(50);
    int r = d1_step(&c, &s, &u);
    CHECK_EQ(r, D1_INVERTED | D1_FLAG_SECTION_CHANGED);
    /* pole PD -40 * (0 - 0.2) = +8 V, plus cart PD -2 * (x_T - x) = 0 (x = x_T = 0.05) */
    CHECK_EQ(u, -40 * -13107);
    r = d1_step(&c, &s, &u);
    CHECK_EQ(r, D1_INVERTED);
    /* stays while within release_angle */
    s.theta = Q16_MILLI(-500);
    CHECK_EQ(d1_step(&c, &s, &u), D1_INVERTED);
    /* falls beyond release_angle: initialise */
    s.theta = Q16_MILLI(700);
    CHECK_EQ(d1_step(&c, &s, &u), D1_INIT | D1_FLAG_SECTION_CHANGED);
    /* hold rule: after inverted_hold_ticks in INVERTED, initialise (seed: after 3 s) */
    d1_reset(&c);
    s.theta = 0;
    s.x = 0;
    CHECK_EQ(d1_step(&c, &s, &u), D1_INVERTED);
    int left_at = -1;
    for (int k = 1; k <= 400 && left_at < 0; k++) {
        if ((d1_step(&c, &s, &u) & D1_SECTION_MASK) == D1_INIT) left_at = k;
    }
    CHECK_EQ(left_at, 300);
}

static void test_d1_omega_rule_and_errors(void)
{
    d1_ctrl_t c;
    d1_config_t cfg = d1_cfg();
    cfg.renew = D1_RENEW_OMEGA_ZERO;
    cfg.max_ticks = 1000;
    CHECK_EQ(d1_init(&c, &cfg), MFLC_OK);
    q16_t u;
    d1_sensors_t s = hanging(0);
    s.omega = Q16_INT(1);
    CHECK_EQ(d1_step(&c, &s, &u), D1_SWING | D1_FLAG_DECISION);
    d1_set_dx(&c, Q16_MILLI(100));
    CHECK_EQ(d1_step(&c, &s, &u), D1_SWING);
    s.omega = Q16_MILLI(10);
    CHECK_EQ(d1_step(&c, &s, &u), D1_SWING);
    s.omega = Q16_MILLI(-10); /* zero crossing of omega: renew */
    CHECK_EQ(d1_step(&c, &s, &u), D1_SWING | D1_FLAG_DECISION);
    CHECK_EQ(d1_step(NULL, &s, &u), MFLC_ERR_ARG);
    d1_config_t bad = d1_cfg();
    bad.max_ticks = 0;
    CHECK_EQ(d1_init(&c, &bad), MFLC_ERR_ARG);
    bad = d1_cfg();
    bad.release_angle = Q16_MILLI(100); /* release < capture */
    CHECK_EQ(d1_init(&c, &bad), MFLC_ERR_ARG);
    bad = d1_cfg();
    bad.swing_pd.dt = 0;
    CHECK_EQ(d1_init(&c, &bad), MFLC_ERR_ARG);
}

/* Lean PD kp = 100 V/rad, pole held at theta = 0: V = 100 * theta_T per sample. */
static void test_d2_lean_budget(void)
{
    d2_lean_t c;
    d2_lean_config_t cfg = {pdc(Q16_INT(100), 0, Q16_INT(24))};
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

static void test_d2_drone(void)
{
    d2_drone_t c;
    d2_drone_config_t cfg = {pdc(Q16_MILLI(200), Q16_MILLI(100), Q16_INT(1)), pdc(Q16_MILLI(-200), Q16_MILLI(-100), Q16_INT(1)),
                             Q16_INT(1), 100, Q16_MILLI(250), 0};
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
}

/* One decision from three knowledges (greedy): rows pick indices 7, 2, 5 -> 0.10, -0.15, 0.0 rad. */
static void test_d2_drone_decide(void)
{
    d2_drone_t c;
    d2_drone_config_t cfg = {pdc(Q16_MILLI(200), 0, Q16_INT(1)), pdc(Q16_MILLI(200), 0, Q16_INT(1)), Q16_INT(1), 100,
                             Q16_MILLI(250), 0};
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
    CHECK_EQ(c.learned.roll, Q16_MILLI(-250) + 7 * Q16_MILLI(50));
    CHECK_EQ(c.learned.pitch, Q16_MILLI(-250) + 2 * Q16_MILLI(50));
    CHECK_EQ(c.learned.yaw, Q16_MILLI(-250) + 5 * Q16_MILLI(50));
    const disc_axis_t narrow = {Q16_MILLI(-100), Q16_MILLI(100), Q16_MILLI(50)}; /* 5 points: action 7 has no angle */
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
    CHECK_EQ(d3_merge(rows, 2, 4, &a, &k, qa, ks), MFLC_OK);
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
    CHECK_EQ(d3_merge(r2, 2, 3, &a, &k, NULL, NULL), MFLC_OK);
    CHECK_EQ(a, 1);
    CHECK_EQ(k, 1);
    /* three agents */
    const int16_t h[3] = {4096, 1000, 4096};
    const int16_t *r3[3] = {g, o, h};
    CHECK_EQ(d3_merge(r3, 3, 3, &a, &k, NULL, NULL), MFLC_OK);
    CHECK_EQ(a, 1); /* Q_All = {200, 1000, 100}, K = {1, 2, 0} */
    CHECK_EQ(k, 2);
    /* one agent: plain greedy */
    CHECK_EQ(d3_merge(r3, 1, 3, &a, &k, NULL, NULL), MFLC_OK);
    CHECK_EQ(a, 0);
    CHECK_EQ(k, 0);
    CHECK_EQ(d3_merge(r3, 0, 3, &a, &k, NULL, NULL), MFLC_ERR_ARG);
    CHECK_EQ(d3_merge(r3, 3, 0, &a, &k, NULL, NULL), MFLC_ERR_ARG);
    const int16_t *rn[2] = {g, NULL};
    CHECK_EQ(d3_merge(rn, 2, 3, &a, &k, NULL, NULL), MFLC_ERR_ARG);
}

int main(void)
{
    RUN_TEST(test_d1_substitute_target);
    RUN_TEST(test_d1_renewal_limit_and_init);
    RUN_TEST(test_d1_inverted_section);
    RUN_TEST(test_d1_omega_rule_and_errors);
    RUN_TEST(test_d2_lean_budget);
    RUN_TEST(test_d2_drone);
    RUN_TEST(test_d2_drone_decide);
    RUN_TEST(test_d3_merge);
    return CHECK_DONE();
}
