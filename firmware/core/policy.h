/* policy.h - action selection from a Q-table row: seeded PCG32 PRNG, greedy, epsilon-greedy, roulette. */
#ifndef MFLC_POLICY_H
#define MFLC_POLICY_H

#include <stdbool.h>
#include <stdint.h>

#include "mflc_err.h"

/*
 * PRNG: PCG32 (PCG-XSH-RR 64/32, O'Neill 2014), exactly as the host must replay it
 * (all arithmetic modulo 2^64 / 2^32):
 *     seed(initstate, initseq):  state = 0; inc = (initseq << 1) | 1; next(); state += initstate; next()
 *     next():  old = state
 *              state = old * 6364136223846793005 + inc
 *              xorshifted = (uint32)(((old >> 18) ^ old) >> 27)
 *              rot = (uint32)(old >> 59)
 *              return (xorshifted >> rot) | (xorshifted << ((-rot) & 31))
 * seed(42, 54) gives 0xa15c02b7, 0x7b47f409, 0xba1d3330, ... (the reference pcg32 demo values).
 *
 * Uniform integer in [0, n), n >= 1: Lemire's multiply-high with rejection, exactly unbiased:
 *     x = next(); m = (uint64)x * n; l = (uint32)m
 *     if l < n:  t = (2^32 - n) mod n          (= (uint32)(-n) % n)
 *                while l < t:  x = next(); m = (uint64)x * n; l = (uint32)m
 *     return (uint32)(m >> 32)
 * (the rejection loop runs with probability < n / 2^32 per draw; the host must replay it too).
 *
 * Greedy: argmax over the row, ties broken by the LOWEST index. Consumes no random numbers.
 *
 * Epsilon-greedy: epsilon is a probability in units of 2^-16 (epsilon_q16 in [0, 65536]; 65536 = always
 * explore; 0.1 -> 6554). Every call draws r = next() >> 16 (16 bits); explore iff r < epsilon_q16.
 * Exploring: action = uniform(n_actions) over ALL actions (the greedy one included); otherwise greedy.
 *
 * Roulette (fitness-proportional, seed 2.3.1.3): weights shifted so the worst action keeps a small
 * positive chance:  w_i = q_i - min_j(q_j) + floor   (int64; floor >= 1, in entry LSB)
 * W = sum w_i must be <= 2^32 - 1, else MFLC_ERR_RANGE (int16 entries give w_i <= 65535 + floor, so any
 * row of up to 32768 actions with floor <= 65535 fits); r = uniform(W); action = the first i with
 * w_0 + .. + w_i > r.
 * So P(i) = w_i / W exactly (no bias, the uniform draw is exact).
 */

/* PRNG state (PCG32). */
typedef struct {
    uint64_t state;
    uint64_t inc;
} pcg32_t;

/* Seed the generator (see the algorithm above); same seed and stream -> same sequence. */
void pcg32_seed(pcg32_t *rng, uint64_t initstate, uint64_t initseq);

/* Next 32-bit output. */
uint32_t pcg32_next(pcg32_t *rng);

/* Exactly uniform integer in [0, n); n == 0 returns 0 and draws nothing. */
uint32_t pcg32_below(pcg32_t *rng, uint32_t n);

/* Policy kinds. */
enum policy_kind {
    POLICY_GREEDY = 0,
    POLICY_EPSILON_GREEDY = 1,
    POLICY_ROULETTE = 2,
};

/* Policy configuration. */
typedef struct {
    uint8_t kind;          /* enum policy_kind */
    uint32_t epsilon_q16;  /* epsilon-greedy exploration probability * 65536, 0..65536 */
    int32_t roulette_floor; /* roulette weight of the worst action, entry LSB, >= 1 */
    uint64_t seed;         /* PCG32 initstate */
    uint64_t stream;       /* PCG32 initseq */
} policy_config_t;

/* Policy instance: configuration plus its own PRNG. */
typedef struct {
    policy_config_t cfg;
    pcg32_t rng;
    bool explored; /* last epsilon-greedy selection explored */
} policy_t;

/* Greedy: argmax with ties to the lowest index; MFLC_ERR_ARG if row is NULL or n == 0. */
MFLC_WARN_UNUSED int policy_greedy(const int16_t *row, uint32_t n, uint32_t *action_out);

/* Epsilon-greedy (see above); *explored_out (may be NULL) tells whether it explored. */
MFLC_WARN_UNUSED int policy_epsilon_greedy(pcg32_t *rng, const int16_t *row, uint32_t n, uint32_t epsilon_q16,
                                           uint32_t *action_out, bool *explored_out);

/* Roulette selection with w_i = q_i - min(q) + floor (see above); MFLC_ERR_ARG if floor < 1. */
MFLC_WARN_UNUSED int policy_roulette(pcg32_t *rng, const int16_t *row, uint32_t n, int32_t floor,
                                     uint32_t *action_out);

/* Initialise a policy (validates the configuration and seeds its PRNG). */
MFLC_WARN_UNUSED int policy_init(policy_t *p, const policy_config_t *cfg);

/* Select an action from a row with the configured kind. */
MFLC_WARN_UNUSED int policy_step(policy_t *p, const int16_t *row, uint32_t n, uint32_t *action_out);

/* Re-seed the PRNG from the configuration (replays the same sequence). */
void policy_reset(policy_t *p);

/* Change the kind at run time (e.g. roulette for 2000 episodes, then greedy); PRNG state kept. */
MFLC_WARN_UNUSED int policy_set_kind(policy_t *p, uint8_t kind);

#endif /* MFLC_POLICY_H */
