/* policy.c - PCG32, greedy, epsilon-greedy and roulette selection (algorithms specified in policy.h). */
#include "policy.h"

#include <stddef.h>

/* Seed PCG32 (pcg32_srandom_r). */
void pcg32_seed(pcg32_t *rng, uint64_t initstate, uint64_t initseq)
{
    rng->state = 0u;
    rng->inc = (initseq << 1) | 1u;
    (void)pcg32_next(rng);
    rng->state += initstate;
    (void)pcg32_next(rng);
}

/* PCG-XSH-RR output step. */
uint32_t pcg32_next(pcg32_t *rng)
{
    uint64_t old = rng->state;
    rng->state = old * 6364136223846793005ULL + rng->inc;
    uint32_t xorshifted = (uint32_t)(((old >> 18) ^ old) >> 27);
    uint32_t rot = (uint32_t)(old >> 59);
    return (xorshifted >> rot) | (xorshifted << ((0u - rot) & 31u));
}

/* Lemire's unbiased bounded integer. */
uint32_t pcg32_below(pcg32_t *rng, uint32_t n)
{
    if (n == 0u) return 0u;
    uint64_t m = (uint64_t)pcg32_next(rng) * n;
    uint32_t l = (uint32_t)m;
    if (l < n) {
        uint32_t t = (0u - n) % n;
        while (l < t) {
            m = (uint64_t)pcg32_next(rng) * n;
            l = (uint32_t)m;
        }
    }
    return (uint32_t)(m >> 32);
}

/* Argmax, ties to the lowest index. */
int policy_greedy(const int16_t *row, uint32_t n, uint32_t *action_out)
{
    if (row == NULL || n == 0u || action_out == NULL) return MFLC_ERR_ARG;
    uint32_t best = 0u;
    for (uint32_t i = 1u; i < n; i++) {
        if (row[i] > row[best]) best = i; /* strict: an equal later value never wins */
    }
    *action_out = best;
    return MFLC_OK;
}

/* Epsilon-greedy. */
int policy_epsilon_greedy(pcg32_t *rng, const int16_t *row, uint32_t n, uint32_t epsilon_q16,
                          uint32_t *action_out, bool *explored_out)
{
    if (rng == NULL || row == NULL || n == 0u || action_out == NULL || epsilon_q16 > 65536u) return MFLC_ERR_ARG;
    uint32_t r = pcg32_next(rng) >> 16;
    bool explore = r < epsilon_q16;
    if (explored_out != NULL) *explored_out = explore;
    if (explore) {
        *action_out = pcg32_below(rng, n);
        return MFLC_OK;
    }
    return policy_greedy(row, n, action_out);
}

/* Roulette with weights q_i - min(q) + floor. */
int policy_roulette(pcg32_t *rng, const int16_t *row, uint32_t n, int32_t floor, uint32_t *action_out)
{
    if (rng == NULL || row == NULL || n == 0u || action_out == NULL || floor < 1) return MFLC_ERR_ARG;
    int32_t qmin = row[0];
    for (uint32_t i = 1u; i < n; i++) {
        if (row[i] < qmin) qmin = row[i];
    }
    uint64_t total = 0u;
    for (uint32_t i = 0u; i < n; i++) {
        total += (uint64_t)((int64_t)row[i] - qmin + floor);
    }
    if (total > UINT32_MAX) return MFLC_ERR_RANGE;
    uint32_t r = pcg32_below(rng, (uint32_t)total);
    uint64_t acc = 0u;
    for (uint32_t i = 0u; i < n; i++) {
        acc += (uint64_t)((int64_t)row[i] - qmin + floor);
        if (acc > r) {
            *action_out = i;
            return MFLC_OK;
        }
    }
    *action_out = n - 1u; /* unreachable: acc reaches total > r */
    return MFLC_OK;
}

/* Validate and seed. */
int policy_init(policy_t *p, const policy_config_t *cfg)
{
    if (p == NULL || cfg == NULL) return MFLC_ERR_ARG;
    if (cfg->kind > POLICY_ROULETTE || cfg->epsilon_q16 > 65536u || cfg->roulette_floor < 1) return MFLC_ERR_ARG;
    p->cfg = *cfg;
    policy_reset(p);
    return MFLC_OK;
}

/* Select with the configured kind. */
int policy_step(policy_t *p, const int16_t *row, uint32_t n, uint32_t *action_out)
{
    if (p == NULL) return MFLC_ERR_ARG;
    p->explored = false;
    switch (p->cfg.kind) {
    case POLICY_GREEDY:
        return policy_greedy(row, n, action_out);
    case POLICY_EPSILON_GREEDY:
        return policy_epsilon_greedy(&p->rng, row, n, p->cfg.epsilon_q16, action_out, &p->explored);
    default:
        return policy_roulette(&p->rng, row, n, p->cfg.roulette_floor, action_out);
    }
}

/* Re-seed from the configuration. */
void policy_reset(policy_t *p)
{
    pcg32_seed(&p->rng, p->cfg.seed, p->cfg.stream);
    p->explored = false;
}

/* Change the selection kind. */
int policy_set_kind(policy_t *p, uint8_t kind)
{
    if (p == NULL || kind > POLICY_ROULETTE) return MFLC_ERR_ARG;
    p->cfg.kind = kind;
    return MFLC_OK;
}
