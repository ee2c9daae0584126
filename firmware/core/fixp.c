/* fixp.c - the out-of-line parts of the Q16.16 helpers (fixp.h). */
#include "fixp.h"

/* Sine of an angle x in Q2.30 held in int64 (|x| < 2^46), Q16.16 result in [-1, 1]. The angle is reduced
 * to (-pi, pi] modulo 2 * Q30_PI, folded to [-pi/2, pi/2] by sin(pi - x) = sin(x), and the odd Taylor
 * polynomial of degree 11 is evaluated by Horner in Q2.30 (int64 products < 2^62, each rounded to
 * nearest). Truncation error <= (pi/2)^13 / 13! = 5.7e-8 (0.004 Q16.16 LSB). */
q16_t q16_sin_q30(int64_t x)
{
    /* |x| < 2 pi needs no reduction (x % 2pi == x): the angles of the controllers, without the 64-bit
     * library division the modulo costs on a Cortex-M4 */
    if (x >= 2 * Q30_PI || x <= -2 * Q30_PI) x %= 2 * Q30_PI;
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

