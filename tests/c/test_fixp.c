/* test_fixp.c - Q16.16 helpers against a double reference: rounding, saturation, conversion, angle wrap. */
#include <math.h>
#include <stdio.h>

#include "check.h"
#include "fixp.h"

static double q2d(q16_t q) { return (double)q / 65536.0; }

/* Deterministic test-side generator (xorshift64*), independent of the core's PRNG. */
static uint64_t rs = 0x9E3779B97F4A7C15ull;
static uint64_t rnd(void)
{
    rs ^= rs >> 12; rs ^= rs << 25; rs ^= rs >> 27;
    return rs * 2685821657736338717ull;
}
static uint32_t rnd32(void)
{
    rs ^= rs >> 12; rs ^= rs << 25; rs ^= rs >> 27;
    return (uint32_t)((rs * 2685821657736338717ull) >> 32);
}

static void test_constants(void)
{
    CHECK_NEAR(q2d(Q16_PI), M_PI, 0.5 / 65536.0);
    CHECK_NEAR(q2d(Q16_HALF_PI), M_PI / 2, 0.5 / 65536.0);
    CHECK_EQ(Q16_TWO_PI, 2 * Q16_PI);
    CHECK_EQ(Q16_RATIO(1, 100), 655);       /* 655.36 */
    CHECK_EQ(Q16_MILLI(200), 13107);       /* 13107.2 */
    CHECK_EQ(Q16_MILLI(-200), -13107);
    CHECK_EQ(Q16_MILLI(50), 3277);         /* 3276.8 */
    CHECK_EQ(Q16_MILLI(-250), -16384);
    CHECK_EQ(Q16_INT(-14), -917504);
    CHECK_NEAR(q2d(Q16_G), 9.80665, 0.5 / 65536.0);
}

static void test_mul_div(void)
{
    CHECK_EQ(q16_mul(Q16_ONE, Q16_ONE), Q16_ONE);
    CHECK_EQ(q16_mul(Q16_INT(3), Q16_MILLI(-500)), Q16_MILLI(-1500));
    CHECK_EQ(q16_mul(Q16_INT(30000), Q16_INT(2)), Q16_MAX);  /* saturates, never wraps */
    CHECK_EQ(q16_mul(Q16_INT(-30000), Q16_INT(2)), Q16_MIN);
    CHECK_EQ(q16_mul(Q16_MIN, Q16_MIN), Q16_MAX);
    CHECK_EQ(q16_div(Q16_INT(1), Q16_INT(4)), Q16_MILLI(250));
    CHECK_EQ(q16_div(Q16_INT(1), 0), Q16_MAX);
    CHECK_EQ(q16_div(Q16_INT(-1), 0), Q16_MIN);
    CHECK_EQ(q16_div(Q16_INT(20000), Q16_MILLI(100)), Q16_MAX);
    CHECK_EQ(q16_div(Q16_INT(1), Q16_INT(3)), 21845);        /* 21845.33 */
    CHECK_EQ(q16_div(Q16_INT(-1), Q16_INT(3)), -21845);
    CHECK_EQ(q16_div(Q16_INT(2), Q16_INT(3)), 43691);        /* 43690.67 */
    /* random: error vs exact <= 0.5 LSB when not saturated */
    unsigned bad_mul = 0, bad_div = 0;
    for (int i = 0; i < 100000; i++) {
        q16_t a = (q16_t)rnd32() >> (rnd32() % 16);
        q16_t b = (q16_t)rnd32() >> (rnd32() % 16);
        long double ml = (long double)a * (long double)b / 65536.0L; /* exact on x86 (64-bit mantissa) */
        if (fabsl(ml) < 2147483647.0L) {
            if (fabsl((long double)q16_mul(a, b) - ml) > 0.5L) bad_mul++;
        } else if (q16_mul(a, b) != (ml > 0 ? Q16_MAX : Q16_MIN)) {
            bad_mul++;
        }
        if (b != 0) {
            long double dl = (long double)a * 65536.0L / (long double)b;
            if (fabsl(dl) < 2147483647.0L) {
                if (fabsl((long double)q16_div(a, b) - dl) > 0.5L) bad_div++;
            } else if (q16_div(a, b) != (dl > 0 ? Q16_MAX : Q16_MIN)) {
                bad_div++;
            }
        }
    }
    CHECK_EQ(bad_mul, 0);
    CHECK_EQ(bad_div, 0);
}

static void test_saturation(void)
{
    CHECK_EQ(q16_sat32((int64_t)INT32_MAX + 1), INT32_MAX);
    CHECK_EQ(q16_sat32((int64_t)INT32_MIN - 1), INT32_MIN);
    CHECK_EQ(q16_sat16(40000), INT16_MAX);
    CHECK_EQ(q16_sat16(-40000), INT16_MIN);
    CHECK_EQ(q16_add(Q16_MAX, 1), Q16_MAX);
    CHECK_EQ(q16_sub(Q16_MIN, 1), Q16_MIN);
    CHECK_EQ(q16_abs(Q16_MIN), Q16_MAX);
    CHECK_EQ(q16_neg(Q16_MIN), Q16_MAX);
    CHECK_EQ(q16_from_int(40000), Q16_MAX);
    CHECK_EQ(q16_from_int(-32768), Q16_MIN);
    CHECK_EQ(q16_from_int(-5), -5 * 65536);
    CHECK_EQ(q16_floor_int(Q16_MILLI(-500)), -1);
    CHECK_EQ(q16_clamp(5, -3, 3), 3);
}

static void test_conversion(void)
{
    /* Q16.16 -> Q3.12 entries: 1.0 -> 4096, -8 is the minimum, 8.0 saturates */
    CHECK_EQ(q16_to_entry(Q16_ONE, 12), 4096);
    CHECK_EQ(q16_to_entry(Q16_INT(-8), 12), -32768);
    CHECK_EQ(q16_to_entry(Q16_INT(8), 12), 32767);
    CHECK_EQ(q16_to_entry(8, 12), 1);   /* 8/65536 = 0.5 LSB of Q3.12 -> rounds up */
    CHECK_EQ(q16_to_entry(7, 12), 0);
    CHECK_EQ(q16_to_entry(-8, 12), 0);  /* half toward +inf */
    CHECK_EQ(q16_to_entry(-9, 12), -1);
    CHECK_EQ(q16_from_entry(4096, 12), Q16_ONE);
    CHECK_EQ(q16_from_entry(-32768, 12), Q16_INT(-8));
    CHECK_EQ(q16_from_entry(-1, 15), -2);
    CHECK_EQ(q_convert(3, 0, 16), 3 * 65536);
    CHECK_EQ(q_convert(Q16_MAX, 16, 20), INT32_MAX);
    for (int32_t e = -32768; e <= 32767; e += 7) {
        CHECK_EQ(q16_to_entry(q16_from_entry((int16_t)e, 12), 12), e); /* round trip exact */
    }
}

static void test_wrap(void)
{
    CHECK_EQ(q16_wrap_pi(0), 0);
    CHECK_EQ(q16_wrap_pi(Q16_PI), Q16_PI);        /* pi stays: interval is (-pi, pi] */
    CHECK_EQ(q16_wrap_pi(-Q16_PI), Q16_PI);       /* -pi maps to +pi */
    CHECK_EQ(q16_wrap_pi(Q16_PI + 1), -Q16_PI + 1);
    CHECK_EQ(q16_wrap_pi(Q16_TWO_PI), 0);
    CHECK_EQ(q16_wrap_pi(3 * Q16_PI), Q16_PI);
    CHECK_EQ(q16_wrap_pi(Q16_MAX), 82237);         /* 2147483647 mod 411774 */
    CHECK_EQ(q16_wrap_pi(Q16_MIN), -82238);
    unsigned bad = 0;
    for (int i = 0; i < 100000; i++) {
        q16_t a = (q16_t)rnd32();
        q16_t w = q16_wrap_pi(a);
        int64_t diff = (int64_t)a - w;
        if (!(w > -Q16_PI && w <= Q16_PI) || diff % Q16_TWO_PI != 0) bad++;
    }
    CHECK_EQ(bad, 0);
}

/* q16_sin / q16_cos against libm on the same (quantised) input: <= 1 LSB everywhere (fixp.h bound). */
static void test_sin_cos(void)
{
    CHECK_EQ(q16_sin(0), 0);
    CHECK_EQ(q16_cos(0), Q16_ONE);
    CHECK_EQ(q16_sin(Q16_HALF_PI), Q16_ONE);
    CHECK_EQ(q16_cos(Q16_PI), -Q16_ONE);
    double worst_s = 0, worst_c = 0;
    for (int32_t a = -2 * Q16_TWO_PI; a <= 2 * Q16_TWO_PI; a += 7) {
        double ds = fabs((double)q16_sin(a) - 65536.0 * sin(q2d(a)));
        double dc = fabs((double)q16_cos(a) - 65536.0 * cos(q2d(a)));
        if (ds > worst_s) worst_s = ds;
        if (dc > worst_c) worst_c = dc;
    }
    for (int i = 0; i < 200000; i++) {
        q16_t a = (q16_t)rnd32();
        double ds = fabs((double)q16_sin(a) - 65536.0 * sin(q2d(a)));
        double dc = fabs((double)q16_cos(a) - 65536.0 * cos(q2d(a)));
        if (ds > worst_s) worst_s = ds;
        if (dc > worst_c) worst_c = dc;
    }
    printf("q16_sin max error %.3f LSB, q16_cos %.3f LSB\n", worst_s, worst_c);
    CHECK(worst_s <= 1.0);
    CHECK(worst_c <= 1.0);
}

/* The library-free 64-bit division equals C's / and % on random operands of every size and sign. */
static void test_div64(void)
{
    uint32_t bad = 0;
    for (int k = 0; k < 200000; k++) {
        uint64_t a = rnd(), b = rnd();
        unsigned sa = (unsigned)(rnd() % 64u), sb = (unsigned)(rnd() % 64u);
        a >>= sa;
        b >>= sb;
        if (b == 0u) b = 1u + (rnd() & 7u);
        uint64_t ur;
        if (fixp_udivmod64(a, b, &ur) != a / b || ur != a % b) bad++;
        int64_t n = (int64_t)a, d = (int64_t)b;
        if (n == INT64_MIN && d == -1) continue;
        int64_t sr;
        if (fixp_sdivmod64(n, d, &sr) != n / d || sr != n % d) bad++;
        if (fixp_sdivmod64(-n / 2, d, &sr) != (-n / 2) / d || sr != (-n / 2) % d) bad++;
    }
    CHECK_EQ(bad, 0u);
    uint64_t r = 0;
    CHECK_EQ(fixp_udivmod64(UINT64_MAX, 1u, &r), UINT64_MAX);
    CHECK_EQ(r, 0u);
    CHECK_EQ(fixp_udivmod64(UINT64_MAX, UINT64_MAX, &r), 1u);
    CHECK_EQ(fixp_udivmod64(5u, 0u, &r), UINT64_MAX); /* defined for d == 0: no trap */
    CHECK_EQ(r, 5u);
    CHECK_EQ(fixp_sdivmod64(-7, 2, NULL), -3);
    CHECK_EQ(q16_div_round64(-7, 2), -4); /* half away from zero */
    CHECK_EQ(q16_div_round64(7, -2), -4);
    CHECK_EQ(q16_div_round64(INT64_MIN + 1, INT64_MAX), -1);
}

int main(void)
{
    RUN_TEST(test_constants);
    RUN_TEST(test_mul_div);
    RUN_TEST(test_saturation);
    RUN_TEST(test_conversion);
    RUN_TEST(test_wrap);
    RUN_TEST(test_sin_cos);
    RUN_TEST(test_div64);
    return CHECK_DONE();
}
