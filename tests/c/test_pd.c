/* test_pd.c - PD/PID against a double reference (LSB bound), saturation, anti-windup, closed loop physics. */
#include <math.h>

#include "check.h"
#include "pd.h"

static double q2d(q16_t q) { return (double)q / 65536.0; }
static q16_t d2q(double d) { return (q16_t)lround(d * 65536.0); }

static uint64_t rs = 0x0123456789ABCDEFull;
static uint32_t rnd32(void)
{
    rs ^= rs >> 12; rs ^= rs << 25; rs ^= rs >> 27;
    return (uint32_t)((rs * 2685821657736338717ull) >> 32);
}
/* Uniform double in [-a, a]. */
static double urand(double a) { return ((double)rnd32() / 4294967296.0 * 2.0 - 1.0) * a; }

static pd_config_t cfg_pd(double kp, double ki, double kd, double lim, uint8_t deriv)
{
    pd_config_t c = {d2q(kp), d2q(ki), d2q(kd), Q16_RATIO(1, 100), d2q(-lim), d2q(lim), deriv};
    return c;
}

/* Bound: with the same quantised gains and inputs, the fixed-point output differs from the exact real
 * result by at most 1 LSB (two products rounded to 0.5 LSB each) when not saturated; we assert <= 2 LSB. */
static void test_reference_rate_mode(void)
{
    pd_t pd;
    unsigned bad = 0, n = 0;
    for (int i = 0; i < 20000; i++) {
        pd_config_t c = cfg_pd(urand(200), 0, urand(50), 1000, PD_DERIV_RATE);
        CHECK_EQ(pd_init(&pd, &c), MFLC_OK);
        q16_t sp = d2q(urand(5)), y = d2q(urand(5)), r = d2q(urand(20));
        double ref = q2d(c.kp) * (q2d(sp) - q2d(y)) - q2d(c.kd) * q2d(r);
        q16_t u = pd_step(&pd, sp, y, r);
        if (fabs(ref) < 999.0) {
            n++;
            if (fabs(q2d(u) - ref) > 2.0 / 65536.0) {
                bad++;
                fprintf(stderr, "kp %d kd %d sp %d y %d r %d -> u %d ref %.3f\n", c.kp, c.kd, sp, y, r, u, ref * 65536);
            }
        } else if (fabs(ref) > 1001.0 && u != (ref > 0 ? c.out_max : c.out_min)) {
            bad++;
        }
    }
    CHECK_EQ(bad, 0);
    CHECK(n > 10000);
}

/* Finite-difference modes: D = -kd (y - y_prev)/dt or kd (e - e_prev)/dt; bound <= 2 LSB as well. */
static void test_reference_difference_modes(void)
{
    for (uint8_t mode = PD_DERIV_MEASUREMENT; mode <= PD_DERIV_ERROR; mode++) {
        pd_t pd;
        pd_config_t c = cfg_pd(37.5, 0, 0.8, 30000, mode);
        CHECK_EQ(pd_init(&pd, &c), MFLC_OK);
        double dt = q2d(c.dt);
        q16_t prev_y = 0, prev_e = 0;
        unsigned bad = 0;
        for (int k = 0; k < 5000; k++) {
            q16_t sp = d2q(urand(1)), y = d2q(urand(1));
            q16_t e = sp - y;
            double d = 0;
            if (k > 0) {
                d = mode == PD_DERIV_MEASUREMENT ? -q2d(c.kd) * (q2d(y) - q2d(prev_y)) / dt
                                                 : q2d(c.kd) * (q2d(e) - q2d(prev_e)) / dt;
            }
            double ref = q2d(c.kp) * q2d(e) + d;
            q16_t u = pd_step(&pd, sp, y, 0);
            if (fabs(q2d(u) - ref) > 2.0 / 65536.0) bad++;
            prev_y = y;
            prev_e = e;
        }
        CHECK_EQ(bad, 0);
    }
}

static void test_saturation(void)
{
    pd_t pd;
    pd_config_t c = cfg_pd(1000, 0, 0, 12, PD_DERIV_RATE);
    CHECK_EQ(pd_init(&pd, &c), MFLC_OK);
    CHECK_EQ(pd_step(&pd, Q16_INT(1), 0, 0), Q16_INT(12));
    CHECK(pd.saturated);
    CHECK_EQ(pd_step(&pd, Q16_INT(-1), 0, 0), Q16_INT(-12));
    CHECK_EQ(pd_step(&pd, Q16_MAX, Q16_MIN, Q16_MIN), Q16_INT(12)); /* extremes: no overflow, no wrap */
    CHECK_EQ(pd_step(&pd, Q16_MIN, Q16_MAX, Q16_MAX), Q16_INT(-12));
    CHECK_EQ(pd_step(&pd, 66, 0, 0), 66000); /* 1000 V/m * 66 LSB = 66000 LSB (1.007 V), unsaturated */
    CHECK(!pd.saturated);
    pd_config_t bad = c;
    bad.dt = 0;
    CHECK_EQ(pd_init(&pd, &bad), MFLC_ERR_ARG);
    bad = c;
    bad.out_min = Q16_INT(13);
    CHECK_EQ(pd_init(&pd, &bad), MFLC_ERR_ARG);
    bad = c;
    bad.deriv = 7;
    CHECK_EQ(pd_init(&pd, &bad), MFLC_ERR_ARG);
    CHECK_EQ(pd_init(NULL, &c), MFLC_ERR_ARG);
}

static void test_anti_windup(void)
{
    pd_t pd;
    /* kp*e alone saturates: the integrator must not move while pushing further into the limit */
    pd_config_t c = cfg_pd(10, 5, 0, 1, PD_DERIV_RATE);
    CHECK_EQ(pd_init(&pd, &c), MFLC_OK);
    for (int k = 0; k < 1000; k++) (void)pd_step(&pd, Q16_INT(10), 0, 0);
    CHECK_EQ(pd.integral, 0);
    /* the moment the error reverses, the output leaves saturation at once (no wound-up integral) */
    /* e = -3277 LSB: kp e = -32770 LSB, ki e dt = round(round(5 e) * 655 / 2^16) = -164 LSB */
    CHECK_EQ(pd_step(&pd, 0, Q16_MILLI(50), 0), -32770 - 164);
    /* small error, integral alone approaches the limit and is clamped there */
    pd_config_t c2 = cfg_pd(0, 100, 0, 1, PD_DERIV_RATE);
    CHECK_EQ(pd_init(&pd, &c2), MFLC_OK);
    for (int k = 0; k < 10000; k++) (void)pd_step(&pd, Q16_INT(1), 0, 0);
    /* each increment is ki e dt = 65500 LSB; the 2nd would exceed 1 V so conditional integration stops */
    CHECK_EQ(pd.integral, 65500);
    CHECK_EQ(pd_step(&pd, Q16_INT(1), 0, 0), 65500);
    /* reset clears it */
    pd_reset(&pd);
    CHECK_EQ(pd.integral, 0);
}

/* Double integrator x'' = u (unit mass), PD kp = 4, kd = 4: omega_n = 2 rad/s, zeta = 1 (critically
 * damped). Step 0 -> 1 m: e(t) = (1 + 2t) exp(-2t), so after 5 s the error is 11 e^-10 = 5.0e-4 m and there
 * is no overshoot (discrete 10 ms: allow 1 mm / 1 %). */
static void test_closed_loop_pd(void)
{
    pd_t pd;
    pd_config_t c = cfg_pd(4, 0, 4, 100, PD_DERIV_RATE);
    CHECK_EQ(pd_init(&pd, &c), MFLC_OK);
    double x = 0, v = 0, xmax = 0, dt = 0.01;
    for (int k = 0; k < 500; k++) {
        double u = q2d(pd_step(&pd, Q16_ONE, d2q(x), d2q(v)));
        v += u * dt;
        x += v * dt;
        if (x > xmax) xmax = x;
    }
    CHECK_NEAR(x, 1.0, 1e-3);
    CHECK(xmax < 1.01);
    double expect = 1.0 - 11.0 * exp(-10.0);
    CHECK_NEAR(x, expect, 1e-3);
}

/* Same plant with a constant disturbance force -0.5: PD settles at e = 0.5 / kp = 0.125 m; PID (ki = 1,
 * poles -1, -0.38, -2.62) removes the offset: after 40 s the error is below 1 cm. */
static void test_closed_loop_pid(void)
{
    for (int with_i = 0; with_i <= 1; with_i++) {
        pd_t pd;
        pd_config_t c = cfg_pd(4, with_i ? 1 : 0, 4, 100, PD_DERIV_RATE);
        CHECK_EQ(pd_init(&pd, &c), MFLC_OK);
        double x = 0, v = 0, dt = 0.01;
        for (int k = 0; k < 4000; k++) {
            double u = q2d(pd_step(&pd, Q16_ONE, d2q(x), d2q(v)));
            v += (u - 0.5) * dt;
            x += v * dt;
        }
        if (with_i) CHECK_NEAR(x, 1.0, 0.01);
        else CHECK_NEAR(x, 1.0 - 0.125, 0.005);
    }
}

/* Derivative on measurement has no setpoint kick; on error it does (kd * step / dt). */
static void test_derivative_kick(void)
{
    pd_t pm, pe;
    pd_config_t cm = cfg_pd(0, 0, 1, 1000, PD_DERIV_MEASUREMENT);
    pd_config_t ce = cfg_pd(0, 0, 1, 1000, PD_DERIV_ERROR);
    CHECK_EQ(pd_init(&pm, &cm), MFLC_OK);
    CHECK_EQ(pd_init(&pe, &ce), MFLC_OK);
    CHECK_EQ(pd_step(&pm, 0, 0, 0), 0);
    CHECK_EQ(pd_step(&pe, 0, 0, 0), 0);
    CHECK_EQ(pd_step(&pm, Q16_ONE, 0, 0), 0);
    CHECK_NEAR(q2d(pd_step(&pe, Q16_ONE, 0, 0)), 1.0 / q2d(ce.dt), 1e-3); /* 100.06 V */
}

int main(void)
{
    RUN_TEST(test_reference_rate_mode);
    RUN_TEST(test_reference_difference_modes);
    RUN_TEST(test_saturation);
    RUN_TEST(test_anti_windup);
    RUN_TEST(test_closed_loop_pd);
    RUN_TEST(test_closed_loop_pid);
    RUN_TEST(test_derivative_kick);
    return CHECK_DONE();
}
