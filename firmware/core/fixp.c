/* fixp.c - the out-of-line parts of the Q16.16 helpers (fixp.h). */
#include "fixp.h"

#include <stddef.h>

/* Sine of an angle x in Q2.30 held in int64 (|x| < 2^46), Q16.16 result in [-1, 1]. The angle is reduced
 * to (-pi, pi] modulo 2 * Q30_PI, folded to [-pi/2, pi/2] by sin(pi - x) = sin(x), and the odd Taylor
 * polynomial of degree 11 is evaluated by Horner in Q2.30 (int64 products < 2^62, each rounded to
 * nearest). Truncation error <= (pi/2)^13 / 13! = 5.7e-8 (0.004 Q16.16 LSB). */
q16_t q16_sin_q30(int64_t x)
{
    /* |x| < 2 pi needs no reduction (x % 2pi == x): the angles of the controllers, without a 64-bit
     * division */
    if (x >= 2 * Q30_PI || x <= -2 * Q30_PI) (void)fixp_sdivmod64(x, 2 * Q30_PI, &x);
    if (x > Q30_PI) x -= 2 * Q30_PI;
    else if (x <= -Q30_PI) x += 2 * Q30_PI;
    if (x > Q30_HALF_PI) x = Q30_PI - x;
    else if (x < -Q30_HALF_PI) x = -Q30_PI - x;
    const int64_t half = (int64_t)1 << 29;
    int64_t x2 = (x * x + half) >> 30;         /* <= 2.47 * 2^30 */
    int64_t p = -27;                           /* -2^30 / 11! */
    p = 2959 + ((p * x2 + half) >> 30);        /* 2^30 / 9! */
    p = -213044 + ((p * x2 + half) >> 30);     /* -2^30 / 7! */
    p = 8947849 + ((p * x2 + half) >> 30);     /* 2^30 / 5! */
    p = -178956971 + ((p * x2 + half) >> 30);  /* -2^30 / 3! */
    p = 1073741824 + ((p * x2 + half) >> 30);  /* 2^30 */
    int64_t s = (x * p + half) >> 30;          /* Q2.30, |s| <= 2^30 + rounding */
    return (q16_t)((s + 8192) >> 14);
}

/* Unsigned 64-bit division: see fixp.h. */
uint64_t fixp_udivmod64(uint64_t n, uint64_t d, uint64_t *rem_out)
{
    uint64_t q = 0;
    if (d == 0u) {
        q = UINT64_MAX;
    } else if ((n >> 32) == 0u && (d >> 32) == 0u) {
        q = (uint32_t)n / (uint32_t)d;
        n -= q * d;
    } else if (n >= d) {
        int shift = __builtin_clzll(d) - __builtin_clzll(n); /* both nonzero; d << shift <= n */
        d <<= shift;
        for (int i = 0; i <= shift; i++) {
            q <<= 1;
            if (n >= d) {
                n -= d;
                q |= 1u;
            }
            d >>= 1;
        }
    }
    if (rem_out != NULL) *rem_out = n;
    return q;
}

/* Signed 64-bit division on the magnitudes: see fixp.h. */
int64_t fixp_sdivmod64(int64_t n, int64_t d, int64_t *rem_out)
{
    uint64_t un = n < 0 ? 0u - (uint64_t)n : (uint64_t)n;
    uint64_t ud = d < 0 ? 0u - (uint64_t)d : (uint64_t)d;
    uint64_t ur;
    uint64_t uq = fixp_udivmod64(un, ud, &ur);
    if (rem_out != NULL) *rem_out = n < 0 ? (int64_t)(0u - ur) : (int64_t)ur;
    return ((n < 0) != (d < 0)) ? (int64_t)(0u - uq) : (int64_t)uq;
}
