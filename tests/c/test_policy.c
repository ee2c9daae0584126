/* test_policy.c - PCG32 reference values, argmax ties, chi-square fits of epsilon-greedy and roulette, replay. */
#include <math.h>

#include "check.h"
#include "policy.h"

/* Upper critical value of chi-square with k degrees of freedom at p = 0.001 (Wilson-Hilferty; within ~2 %
 * of the exact value and on the conservative side for small k: k = 4 gives 18.7 vs 18.47). */
static double chi2_crit_p001(int k)
{
    const double z = 3.090232; /* standard normal upper 0.001 quantile */
    double a = 2.0 / (9.0 * k);
    double t = 1.0 - a + z * sqrt(a);
    return k * t * t * t;
}

/* Pearson chi-square statistic of counts against probabilities. */
static double chi2(const unsigned *counts, const double *p, int n, unsigned total)
{
    double s = 0;
    for (int i = 0; i < n; i++) {
        double e = p[i] * total;
        s += (counts[i] - e) * (counts[i] - e) / e;
    }
    return s;
}

static void test_pcg32_reference(void)
{
    /* the pcg32 reference demo: pcg32_srandom_r(&rng, 42u, 54u) */
    static const uint32_t want[6] = {0xa15c02b7u, 0x7b47f409u, 0xba1d3330u, 0x83d2f293u, 0xbfa4784bu, 0xcbed606eu};
    pcg32_t r;
    pcg32_seed(&r, 42u, 54u);
    for (int i = 0; i < 6; i++) CHECK_EQ(pcg32_next(&r), want[i]);
}

static void test_below_uniform(void)
{
    pcg32_t r;
    pcg32_seed(&r, 1u, 2u);
    enum { N = 7, DRAWS = 200000 };
    unsigned c[N] = {0}, out = 0;
    for (int i = 0; i < DRAWS; i++) {
        uint32_t x = pcg32_below(&r, N);
        if (x < N) c[x]++;
        else out++;
    }
    CHECK_EQ(out, 0);
    double p[N];
    for (int i = 0; i < N; i++) p[i] = 1.0 / N;
    CHECK(chi2(c, p, N, DRAWS) < chi2_crit_p001(N - 1));
    CHECK_EQ(pcg32_below(&r, 1), 0);
    CHECK_EQ(pcg32_below(&r, 0), 0);
    /* n = 2^32 - 1 triggers the rejection path sometimes; results stay in range */
    for (int i = 0; i < 1000; i++) out += pcg32_below(&r, 0xFFFFFFFFu) >= 0xFFFFFFFFu;
    CHECK_EQ(out, 0);
}

static void test_greedy_ties(void)
{
    uint32_t a = 99;
    const int16_t r1[4] = {3, 5, 5, 1};
    CHECK_EQ(policy_greedy(r1, 4, &a), MFLC_OK);
    CHECK_EQ(a, 1); /* tie between 1 and 2: lowest index */
    const int16_t r2[5] = {7, 7, 7, 7, 7};
    CHECK_EQ(policy_greedy(r2, 5, &a), MFLC_OK);
    CHECK_EQ(a, 0);
    const int16_t r3[3] = {-32768, -32768, -32767};
    CHECK_EQ(policy_greedy(r3, 3, &a), MFLC_OK);
    CHECK_EQ(a, 2);
    CHECK_EQ(policy_greedy(r3, 0, &a), MFLC_ERR_ARG);
    CHECK_EQ(policy_greedy(NULL, 3, &a), MFLC_ERR_ARG);
}

/* epsilon = 19661/65536 (0.3): P(greedy) = 1 - eps + eps/n, P(other) = eps/n. */
static void test_epsilon_distribution(void)
{
    pcg32_t r;
    pcg32_seed(&r, 2024u, 1u);
    enum { N = 5, DRAWS = 200000 };
    const int16_t row[N] = {10, -4, 300, 299, 0};
    const uint32_t eps = 19661u;
    unsigned c[N] = {0}, explored = 0, errs = 0;
    for (int i = 0; i < DRAWS; i++) {
        uint32_t a = 0;
        bool ex = false;
        errs += policy_epsilon_greedy(&r, row, N, eps, &a, &ex) != MFLC_OK;
        c[a]++;
        explored += ex;
    }
    CHECK_EQ(errs, 0);
    double e = eps / 65536.0, p[N];
    for (int i = 0; i < N; i++) p[i] = e / N;
    p[2] += 1.0 - e;
    double s = chi2(c, p, N, DRAWS);
    CHECK(s < chi2_crit_p001(N - 1));
    unsigned ce[2] = {explored, DRAWS - explored};
    double pe[2] = {e, 1 - e};
    CHECK(chi2(ce, pe, 2, DRAWS) < chi2_crit_p001(1));
    /* epsilon 0 never explores; 65536 always does */
    uint32_t a;
    bool ex;
    CHECK_EQ(policy_epsilon_greedy(&r, row, N, 0, &a, &ex), MFLC_OK);
    CHECK(!ex);
    CHECK_EQ(a, 2);
    CHECK_EQ(policy_epsilon_greedy(&r, row, N, 65536u, &a, &ex), MFLC_OK);
    CHECK(ex);
    CHECK_EQ(policy_epsilon_greedy(&r, row, N, 65537u, &a, &ex), MFLC_ERR_ARG);
}

/* w = q - min(q) + floor: row {0, 100, 300, -50}, floor 10 -> w = {60, 160, 360, 10}, W = 590. */
static void test_roulette_distribution(void)
{
    pcg32_t r;
    pcg32_seed(&r, 99u, 7u);
    enum { N = 4, DRAWS = 200000 };
    const int16_t row[N] = {0, 100, 300, -50};
    unsigned c[N] = {0}, errs = 0;
    for (int i = 0; i < DRAWS; i++) {
        uint32_t a = 0;
        errs += policy_roulette(&r, row, N, 10, &a) != MFLC_OK;
        c[a]++;
    }
    CHECK_EQ(errs, 0);
    const double p[N] = {60.0 / 590, 160.0 / 590, 360.0 / 590, 10.0 / 590};
    CHECK(chi2(c, p, N, DRAWS) < chi2_crit_p001(N - 1));
    /* all equal: uniform (every w = floor) */
    const int16_t flat[3] = {-7, -7, -7};
    unsigned cf[3] = {0};
    for (int i = 0; i < 30000; i++) {
        uint32_t a = 0;
        errs += policy_roulette(&r, flat, 3, 1, &a) != MFLC_OK;
        cf[a]++;
    }
    CHECK_EQ(errs, 0);
    const double pf[3] = {1.0 / 3, 1.0 / 3, 1.0 / 3};
    CHECK(chi2(cf, pf, 3, 30000) < chi2_crit_p001(2));
    /* full int16 range does not overflow */
    const int16_t ext[2] = {-32768, 32767};
    uint32_t a;
    CHECK_EQ(policy_roulette(&r, ext, 2, 1, &a), MFLC_OK);
    CHECK_EQ(policy_roulette(&r, ext, 2, 0, &a), MFLC_ERR_ARG);
}

/* Golden sequences, generated by the host's Python replica of policy.h's algorithms (seed 7, stream 3). */
static void test_replay_golden(void)
{
    const int16_t row[4] = {0, 100, 300, -50};
    static const uint8_t roul[16] = {2, 2, 2, 2, 2, 0, 2, 2, 2, 2, 0, 2, 2, 0, 2, 2};
    static const uint8_t epsg[16] = {2, 2, 2, 0, 2, 2, 2, 2, 3, 2, 3, 2, 2, 2, 2, 0};
    pcg32_t r;
    uint32_t a;
    pcg32_seed(&r, 7u, 3u);
    for (int i = 0; i < 16; i++) {
        CHECK_EQ(policy_roulette(&r, row, 4, 10, &a), MFLC_OK);
        CHECK_EQ(a, roul[i]);
    }
    pcg32_seed(&r, 7u, 3u);
    for (int i = 0; i < 16; i++) {
        CHECK_EQ(policy_epsilon_greedy(&r, row, 4, 32768u, &a, NULL), MFLC_OK);
        CHECK_EQ(a, epsg[i]);
    }
}

static void test_determinism(void)
{
    policy_config_t cfg = {POLICY_ROULETTE, 0, 5, 12345u, 678u};
    policy_t p1, p2;
    CHECK_EQ(policy_init(&p1, &cfg), MFLC_OK);
    CHECK_EQ(policy_init(&p2, &cfg), MFLC_OK);
    const int16_t row[6] = {1, 2, 3, 40, 5, 6};
    uint32_t seq[500];
    unsigned diff = 0;
    for (int i = 0; i < 500; i++) {
        uint32_t a1, a2;
        CHECK_EQ(policy_step(&p1, row, 6, &a1), MFLC_OK);
        CHECK_EQ(policy_step(&p2, row, 6, &a2), MFLC_OK);
        seq[i] = a1;
        diff += a1 != a2;
    }
    CHECK_EQ(diff, 0);
    policy_reset(&p1); /* replays */
    diff = 0;
    for (int i = 0; i < 500; i++) {
        uint32_t a;
        CHECK_EQ(policy_step(&p1, row, 6, &a), MFLC_OK);
        diff += a != seq[i];
    }
    CHECK_EQ(diff, 0);
    cfg.seed = 12346u; /* another seed: another sequence */
    CHECK_EQ(policy_init(&p2, &cfg), MFLC_OK);
    diff = 0;
    for (int i = 0; i < 500; i++) {
        uint32_t a;
        CHECK_EQ(policy_step(&p2, row, 6, &a), MFLC_OK);
        diff += a != seq[i];
    }
    CHECK(diff > 100);
    /* switching to greedy after the roulette phase (seed 2.3.1.3) */
    CHECK_EQ(policy_set_kind(&p1, POLICY_GREEDY), MFLC_OK);
    uint32_t a;
    CHECK_EQ(policy_step(&p1, row, 6, &a), MFLC_OK);
    CHECK_EQ(a, 3);
    CHECK_EQ(policy_set_kind(&p1, 9), MFLC_ERR_ARG);
    policy_config_t bad = cfg;
    bad.roulette_floor = 0;
    CHECK_EQ(policy_init(&p1, &bad), MFLC_ERR_ARG);
    bad = cfg;
    bad.kind = 3;
    CHECK_EQ(policy_init(&p1, &bad), MFLC_ERR_ARG);
}

int main(void)
{
    RUN_TEST(test_pcg32_reference);
    RUN_TEST(test_below_uniform);
    RUN_TEST(test_greedy_ties);
    RUN_TEST(test_epsilon_distribution);
    RUN_TEST(test_roulette_distribution);
    RUN_TEST(test_replay_golden);
    RUN_TEST(test_determinism);
    return CHECK_DONE();
}
