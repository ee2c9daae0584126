/* test_discretise.c - bins of the seed's axes (Table 2.4, 3.2, 3.5, 4.2), row-major index, hash golden value. */
#include "check.h"
#include "discretise.h"

/* Table 2.4 axes, Q16.16 raw = round(value * 65536). */
static const disc_axis_t AX_X = {-65536, 65536, 13107};        /* x: -1.0 .. 1.0 step 0.2 */
static const disc_axis_t AX_OMEGA = {-917504, 917504, 131072}; /* omega: -14 .. 14 step 2 */
static const disc_axis_t AX_DX = {-13107, 13107, 3277};        /* dx: -0.2 .. 0.2 step 0.05 */

static uint32_t bins(const disc_axis_t *a)
{
    uint32_t n = 0;
    CHECK_EQ(disc_axis_bins(a, &n), MFLC_OK);
    return n;
}

static uint32_t idx(const disc_axis_t *a, q16_t v)
{
    uint32_t i = 999;
    CHECK_EQ(disc_axis_index(a, v, &i), MFLC_OK);
    return i;
}

static void test_seed_axes(void)
{
    CHECK_EQ(bins(&AX_X), 11);
    CHECK_EQ(bins(&AX_OMEGA), 15);
    CHECK_EQ(bins(&AX_DX), 9);
    disc_axis_t theta_t = {Q16_INT(-1), Q16_INT(1), Q16_MILLI(50)}; /* Table 3.2: 41 */
    disc_axis_t vout = {0, Q16_INT(100), Q16_INT(20)};              /* Table 3.2: 6 */
    disc_axis_t pos = {Q16_INT(-10), Q16_INT(10), Q16_INT(2)};      /* Table 3.5: 11 */
    disc_axis_t ang = {Q16_MILLI(-250), Q16_MILLI(250), Q16_MILLI(50)}; /* Table 3.5: 11 */
    disc_axis_t d_o = {Q16_INT(-2), Q16_INT(2), Q16_MILLI(500)};    /* Table 4.2: 9 */
    disc_axis_t trav = {Q16_MILLI(100), Q16_MILLI(500), Q16_MILLI(200)}; /* Table 4.2: 3 */
    CHECK_EQ(bins(&theta_t), 41);
    CHECK_EQ(bins(&vout), 6);
    CHECK_EQ(bins(&pos), 11);
    CHECK_EQ(bins(&ang), 11);
    CHECK_EQ(bins(&d_o), 9);
    CHECK_EQ(bins(&trav), 3);
}

static void test_nearest_point(void)
{
    CHECK_EQ(idx(&AX_X, Q16_INT(-1)), 0);
    CHECK_EQ(idx(&AX_X, 0), 5);         /* the rest state is the centre of a bin */
    CHECK_EQ(idx(&AX_X, Q16_INT(1)), 10);
    CHECK_EQ(idx(&AX_X, Q16_INT(2)), 10); /* clamped to the edge bins */
    CHECK_EQ(idx(&AX_X, Q16_INT(-5)), 0);
    CHECK_EQ(idx(&AX_X, Q16_MIN), 0);
    CHECK_EQ(idx(&AX_X, Q16_MAX), 10);
    /* half-way between points 5 (min + 5 step = -1) and 6 is min + 5.5 step = 6552.5 LSB */
    CHECK_EQ(idx(&AX_X, 6552), 5);
    CHECK_EQ(idx(&AX_X, 6553), 6);
    CHECK_EQ(idx(&AX_X, -6552), 5);
    CHECK_EQ(idx(&AX_X, -6554), 5); /* half-way 4..5 is -6554.5 */
    CHECK_EQ(idx(&AX_X, -6555), 4);
    CHECK_EQ(idx(&AX_OMEGA, Q16_INT(3)), 9);  /* exactly half-way 2..4 goes up */
    CHECK_EQ(idx(&AX_OMEGA, Q16_INT(3) - 1), 8);
    /* every value maps to a point no farther than any other point */
    unsigned bad = 0;
    for (int32_t v = -200000; v <= 200000; v += 97) {
        uint32_t i = idx(&AX_X, v);
        int64_t di = (int64_t)v - (AX_X.min + (int64_t)i * AX_X.step);
        if (di < 0) di = -di;
        for (uint32_t j = 0; j < 11; j++) {
            int64_t dj = (int64_t)v - (AX_X.min + (int64_t)j * AX_X.step);
            if (dj < 0) dj = -dj;
            if (dj < di) bad++;
        }
    }
    CHECK_EQ(bad, 0);
}

static void test_action_values(void)
{
    q16_t v = 0;
    CHECK_EQ(disc_axis_value(&AX_DX, 0, &v), MFLC_OK);
    CHECK_EQ(v, -13107);
    CHECK_EQ(disc_axis_value(&AX_DX, 4, &v), MFLC_OK);
    CHECK_EQ(v, -13107 + 4 * 3277); /* 1 LSB from 0: p_i = min + i*step on the quantised step */
    CHECK_EQ(disc_axis_value(&AX_DX, 8, &v), MFLC_OK);
    CHECK_EQ(v, -13107 + 8 * 3277);
    CHECK_EQ(disc_axis_value(&AX_DX, 9, &v), MFLC_ERR_RANGE);
    for (uint32_t i = 0; i < 9; i++) {
        CHECK_EQ(disc_axis_value(&AX_DX, i, &v), MFLC_OK);
        CHECK_EQ(idx(&AX_DX, v), i); /* value -> index round trip */
    }
}

static void test_state_index(void)
{
    const disc_axis_t axes[2] = {AX_X, AX_OMEGA};
    uint32_t n = 0, s = 0;
    CHECK_EQ(disc_state_count(axes, 2, &n), MFLC_OK);
    CHECK_EQ(n, 165);
    q16_t rest[2] = {0, 0};
    CHECK_EQ(disc_state_index(axes, 2, rest, &s), MFLC_OK);
    CHECK_EQ(s, 5 * 15 + 7); /* row-major, last axis fastest */
    q16_t corner[2] = {Q16_INT(1), Q16_INT(-14)};
    CHECK_EQ(disc_state_index(axes, 2, corner, &s), MFLC_OK);
    CHECK_EQ(s, 10 * 15 + 0);
    q16_t far[2] = {Q16_INT(9), Q16_INT(99)};
    CHECK_EQ(disc_state_index(axes, 2, far, &s), MFLC_OK);
    CHECK_EQ(s, 164);
    /* D2 drone (x, y, vx, vy): 11^4 */
    disc_axis_t pos = {Q16_INT(-10), Q16_INT(10), Q16_INT(2)};
    const disc_axis_t drone[4] = {pos, pos, pos, pos};
    CHECK_EQ(disc_state_count(drone, 4, &n), MFLC_OK);
    CHECK_EQ(n, 14641);
    /* overflow of 2^32 states is an error, not a wrap */
    disc_axis_t big = {0, 65535, 1}; /* 65536 bins > 65535: rejected */
    CHECK_EQ(disc_axis_bins(&big, &n), MFLC_ERR_ARG);
    disc_axis_t k = {0, Q16_INT(9), Q16_ONE}; /* 10 bins */
    disc_axis_t nine_axes[9] = {k, k, k, k, k, k, k, k, k};
    CHECK_EQ(disc_state_count(nine_axes, 9, &n), MFLC_ERR_ARG); /* > DISC_MAX_AXES */
    disc_axis_t a60k = {0, 59999, 1};           /* 60000 bins */
    const disc_axis_t two[2] = {a60k, a60k};    /* 3.6e9 < 2^32 */
    CHECK_EQ(disc_state_count(two, 2, &n), MFLC_OK);
    CHECK_EQ(n, 3600000000u);
    const disc_axis_t three[3] = {a60k, a60k, a60k};
    CHECK_EQ(disc_state_count(three, 3, &n), MFLC_ERR_RANGE);
}

static void test_errors(void)
{
    uint32_t n;
    disc_axis_t zero_step = {0, Q16_ONE, 0};
    disc_axis_t inverted = {Q16_ONE, 0, 100};
    CHECK_EQ(disc_axis_bins(&zero_step, &n), MFLC_ERR_ARG);
    CHECK_EQ(disc_axis_bins(&inverted, &n), MFLC_ERR_ARG);
    CHECK_EQ(disc_axis_index(&zero_step, 0, &n), MFLC_ERR_ARG);
    CHECK_EQ(disc_axis_bins(NULL, &n), MFLC_ERR_ARG);
    disc_axis_t single = {Q16_ONE, Q16_ONE, 100};
    CHECK_EQ(disc_axis_bins(&single, &n), MFLC_OK);
    CHECK_EQ(n, 1);
}

/* The contract's formulas written directly in int64 (as before the 32-bit implementation), the reference. */
static int ref_bins(const disc_axis_t *a, uint32_t *n)
{
    if (a->step <= 0 || a->max < a->min) return MFLC_ERR_ARG;
    int64_t span = (int64_t)a->max - (int64_t)a->min;
    int64_t v = (span + a->step / 2) / a->step + 1;
    if (v > 65535) return MFLC_ERR_ARG;
    *n = (uint32_t)v;
    return MFLC_OK;
}

static int ref_index(const disc_axis_t *a, q16_t v, uint32_t *i)
{
    uint32_t n;
    int rc = ref_bins(a, &n);
    if (rc != MFLC_OK) return rc;
    int64_t num = 2 * ((int64_t)v - (int64_t)a->min) + a->step, den = 2 * (int64_t)a->step;
    int64_t q = num / den;
    if (num % den != 0 && num < 0) q -= 1;
    if (q < 0) q = 0;
    if (q > (int64_t)n - 1) q = (int64_t)n - 1;
    *i = (uint32_t)q;
    return MFLC_OK;
}

/* xorshift32: deterministic test inputs */
static uint32_t rnd(uint32_t *s)
{
    *s ^= *s << 13;
    *s ^= *s >> 17;
    *s ^= *s << 5;
    return *s;
}

/* The 32-bit implementation equals the int64 formulas: random axes of every size (small steps, odd and
 * even, spans up to the whole int32 range) and values around and beyond their ends, plus the exact
 * half-way points, where rounding decides. */
static void test_matches_int64_reference(void)
{
    uint32_t seed = 0x2545F491u;
    unsigned mismatches = 0, checked = 0;
    for (int k = 0; k < 20000; k++) {
        disc_axis_t a;
        uint32_t r = rnd(&seed);
        int32_t lo = (int32_t)rnd(&seed) >> (r % 24u);
        int32_t span = (int32_t)(rnd(&seed) >> (1u + (r >> 8) % 30u));
        int32_t step = (int32_t)(rnd(&seed) >> (1u + (r >> 16) % 31u)) | 1;
        if (k % 3 == 0) step &= ~1; /* even steps too */
        if (step <= 0) step = 2;
        a.min = lo;
        a.max = (int64_t)lo + span > INT32_MAX ? INT32_MAX : lo + span;
        a.step = step;
        uint32_t n1 = 0, n2 = 0;
        int r1 = disc_axis_bins(&a, &n1), r2 = ref_bins(&a, &n2);
        mismatches += (r1 != r2) || (r1 == MFLC_OK && n1 != n2);
        for (int j = 0; j < 8; j++) {
            int64_t v;
            if (j < 4) {
                v = (int64_t)a.min + (int64_t)(rnd(&seed) % ((uint32_t)span + 1u)) - step;
            } else {
                uint32_t p = rnd(&seed) % (n2 ? n2 : 1u);
                v = (int64_t)a.min + (int64_t)p * step + (j == 4 ? step / 2 : (j == 5 ? -(step / 2) : (j == 6 ? step / 2 - 1 : 0)));
            }
            if (v < INT32_MIN) v = INT32_MIN;
            if (v > INT32_MAX) v = INT32_MAX;
            uint32_t i1 = 0, i2 = 0;
            r1 = disc_axis_index(&a, (q16_t)v, &i1);
            r2 = ref_index(&a, (q16_t)v, &i2);
            mismatches += (r1 != r2) || (r1 == MFLC_OK && i1 != i2);
            checked++;
        }
    }
    /* the extremes */
    const disc_axis_t wide = {INT32_MIN, INT32_MAX, INT32_MAX};
    const q16_t vals[] = {INT32_MIN, -1, 0, 1, INT32_MAX / 2, INT32_MAX / 2 + 1, INT32_MAX};
    for (size_t j = 0; j < sizeof vals / sizeof vals[0]; j++) {
        uint32_t i1 = 0, i2 = 0;
        int r1 = disc_axis_index(&wide, vals[j], &i1), r2 = ref_index(&wide, vals[j], &i2);
        mismatches += (r1 != r2) || (r1 == MFLC_OK && i1 != i2);
        checked++;
    }
    CHECK_EQ(mismatches, 0);
    CHECK(checked > 100000u);
}

/* Golden value shared with the host: Python
 *   zlib.crc32(bytes([1, 2, 1, 0]) + struct.pack("<9i", -65536, 65536, 13107, -917504, 917504, 131072,
 *                                                -13107, 13107, 3277))  == 0x188a98f0 */
static void test_hash(void)
{
    const disc_axis_t st[2] = {AX_X, AX_OMEGA};
    uint32_t h = 0, h2 = 0;
    CHECK_EQ(disc_hash(st, 2, &AX_DX, 1, &h), MFLC_OK);
    CHECK_EQ(h, 0x188a98f0u);
    /* the same three axes split (1 state, 2 action) hash differently */
    const disc_axis_t acts[2] = {AX_OMEGA, AX_DX};
    CHECK_EQ(disc_hash(&AX_X, 1, acts, 2, &h2), MFLC_OK);
    CHECK_EQ(h2, 0x86f9846cu);
    CHECK(h != h2);
    /* one LSB of difference changes the hash */
    disc_axis_t x2 = AX_X;
    x2.step += 1;
    const disc_axis_t st2[2] = {x2, AX_OMEGA};
    CHECK_EQ(disc_hash(st2, 2, &AX_DX, 1, &h2), MFLC_OK);
    CHECK(h != h2);
    CHECK_EQ(disc_hash(st, 2, &AX_DX, 1, NULL), MFLC_ERR_ARG);
    const disc_axis_t bad[1] = {{0, 0, 0}};
    CHECK_EQ(disc_hash(bad, 1, NULL, 0, &h), MFLC_ERR_ARG);
    /* the action order is byte 3: zlib.crc32(bytes([1, 2, 1, 1]) + the same axes) == 0x987a8fef */
    CHECK_EQ(disc_hash_ordered(st, 2, &AX_DX, 1, DISC_ORDER_GRID, &h2), MFLC_OK);
    CHECK_EQ(h2, h);
    CHECK_EQ(disc_hash_ordered(st, 2, &AX_DX, 1, DISC_ORDER_CENTRE_OUT, &h2), MFLC_OK);
    CHECK_EQ(h2, 0x987a8fefu);
    CHECK_EQ(disc_hash_ordered(st, 2, &AX_DX, 1, 2u, &h2), MFLC_ERR_ARG);
}

/* Centre-out action order: every grid point once, the middle first, then alternately below and above. */
static void test_centre_out(void)
{
    static const uint32_t want11[11] = {5, 4, 6, 3, 7, 2, 8, 1, 9, 0, 10};
    static const uint32_t want4[4] = {2, 1, 3, 0};
    uint32_t b = 99;
    for (uint32_t i = 0; i < 11u; i++) {
        CHECK_EQ(disc_centre_out_bin(11, i, &b), MFLC_OK);
        CHECK_EQ(b, want11[i]);
    }
    for (uint32_t i = 0; i < 4u; i++) {
        CHECK_EQ(disc_centre_out_bin(4, i, &b), MFLC_OK);
        CHECK_EQ(b, want4[i]);
    }
    for (uint32_t n = 1; n < 40u; n++) { /* a permutation for every n */
        uint64_t seen = 0;
        for (uint32_t i = 0; i < n; i++) {
            CHECK_EQ(disc_centre_out_bin(n, i, &b), MFLC_OK);
            CHECK(b < n);
            seen |= 1ull << b;
        }
        CHECK_EQ(seen, (n == 64u) ? ~0ull : ((1ull << n) - 1u));
    }
    CHECK_EQ(disc_centre_out_bin(11, 11, &b), MFLC_ERR_RANGE);
    CHECK_EQ(disc_centre_out_bin(0, 0, &b), MFLC_ERR_RANGE);
    CHECK_EQ(disc_centre_out_bin(11, 0, NULL), MFLC_ERR_ARG);
}

int main(void)
{
    RUN_TEST(test_seed_axes);
    RUN_TEST(test_nearest_point);
    RUN_TEST(test_action_values);
    RUN_TEST(test_state_index);
    RUN_TEST(test_errors);
    RUN_TEST(test_hash);
    RUN_TEST(test_centre_out);
    RUN_TEST(test_matches_int64_reference);
    return CHECK_DONE();
}
