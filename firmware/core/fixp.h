/* fixp.h - Q16.16 fixed-point helpers: saturating arithmetic, format conversion, angle wrap. */
#ifndef MFLC_FIXP_H
#define MFLC_FIXP_H

#include <stdint.h>

/* Signals are int32 Q16.16 in SI units (m, rad, m/s, rad/s, V): value = raw / 65536.
 * Range [-32768, 32768), LSB 1.53e-5. Arithmetic saturates, never wraps. */
typedef int32_t q16_t;

/* Right shift of a negative value must be arithmetic (true on every compiler this project supports;
 * C11 leaves it implementation-defined, so check it at compile time rather than assume). */
_Static_assert((-3 >> 1) == -2, "arithmetic right shift required");

#define Q16_FRAC_BITS 16
#define Q16_ONE ((q16_t)65536)
#define Q16_HALF ((q16_t)32768)
#define Q16_MAX ((q16_t)INT32_MAX)
#define Q16_MIN ((q16_t)INT32_MIN)

/* Compile-time Q16.16 constant from an integer ratio num/den, rounded to nearest (half away from zero); den > 0.
 * Integer only, so no floating point appears in the core: Q16_RATIO(1, 100) = 0.01 s = 655. */
#define Q16_RATIO(num, den)                                                                       \
    ((q16_t)(((int64_t)(num) * 65536 + ((int64_t)(num) >= 0 ? (int64_t)(den) / 2 : -((int64_t)(den) / 2))) \
             / (int64_t)(den)))
/* Compile-time Q16.16 constant from thousandths: Q16_MILLI(-250) = -0.25. */
#define Q16_MILLI(m) Q16_RATIO((m), 1000)
/* Compile-time Q16.16 constant from an integer. */
#define Q16_INT(i) ((q16_t)((int64_t)(i) * 65536))

/* pi = 3.14159265... * 65536 = 205887.42 -> 205887 (error 0.42 LSB). */
#define Q16_PI ((q16_t)205887)
/* 2*pi is defined as exactly 2*Q16_PI so that the wrap interval (-pi, pi] has width 2*pi exactly in LSB. */
#define Q16_TWO_PI ((q16_t)(2 * 205887))
/* pi/2 = 102943.71 -> 102944. */
#define Q16_HALF_PI ((q16_t)102944)
/* Standard gravity 9.80665 m/s^2 = 642688.6 -> 642689. */
#define Q16_G ((q16_t)642689)

/* Saturate a 64-bit value to int32 (Q16.16 or any int32 format). */
static inline int32_t q16_sat32(int64_t x)
{
    if (x > INT32_MAX) return INT32_MAX;
    if (x < INT32_MIN) return INT32_MIN;
    return (int32_t)x;
}

/* Saturate a 32-bit value to int16 (Q-table entries). */
static inline int16_t q16_sat16(int32_t x)
{
    if (x > INT16_MAX) return INT16_MAX;
    if (x < INT16_MIN) return INT16_MIN;
    return (int16_t)x;
}

/* Q16.16 from an integer, saturating.
 * Scaling and overflow: int32 in -> Q16.16 out; |i| >= 32768 saturates. */
static inline q16_t q16_from_int(int32_t i)
{
    return q16_sat32((int64_t)i * 65536);
}

/* Integer part of a Q16.16 value, rounded toward minus infinity (floor). */
static inline int32_t q16_floor_int(q16_t a)
{
    return a >> 16;
}

/* Saturating addition. Scaling and overflow: Q16.16 + Q16.16 -> Q16.16, int64 sum, saturated to int32. */
static inline q16_t q16_add(q16_t a, q16_t b)
{
    return q16_sat32((int64_t)a + (int64_t)b);
}

/* Saturating subtraction. Scaling and overflow: Q16.16 - Q16.16 -> Q16.16, int64 difference, saturated. */
static inline q16_t q16_sub(q16_t a, q16_t b)
{
    return q16_sat32((int64_t)a - (int64_t)b);
}

/* Saturating negation: -Q16_MIN saturates to Q16_MAX. */
static inline q16_t q16_neg(q16_t a)
{
    return q16_sat32(-(int64_t)a);
}

/* Saturating absolute value: |Q16_MIN| saturates to Q16_MAX. */
static inline q16_t q16_abs(q16_t a)
{
    return a < 0 ? q16_neg(a) : a;
}

/* Clamp a to [lo, hi] (requires lo <= hi). */
static inline q16_t q16_clamp(q16_t a, q16_t lo, q16_t hi)
{
    return a < lo ? lo : (a > hi ? hi : a);
}

/* Round a Q32.32 (or any Q(n+16)) int64 product down by 16 bits to nearest, half toward +infinity.
 * Scaling and overflow: int64 in, int64 out (no saturation; callers saturate). |p| < 2^62 is safe. */
static inline int64_t q16_round_shift16(int64_t p)
{
    return (p + 32768) >> 16;
}

/* Multiply with rounding and saturation.
 * Scaling and overflow: Q16.16 * Q16.16 -> Q32.32 in int64 (exact, |p| <= 2^62), rounded to nearest
 * (half toward +infinity) back to Q16.16, saturated to int32. Error <= 0.5 LSB when not saturated. */
static inline q16_t q16_mul(q16_t a, q16_t b)
{
    return q16_sat32(q16_round_shift16((int64_t)a * (int64_t)b));
}

/* 64-bit division and remainder as C's / and % on uint64_t, without the C library's 64-bit division
 * (__aeabi_uldivmod / __udivmoddi4: about 0.9 KB of the 32 KiB flash budget, issue 15): one hardware
 * 32-bit divide when both operands fit 32 bits, else shift-subtract over the quotient's bits only (a
 * Q16.16 quotient of a Q32.32 numerator: about 17 steps). d == 0 gives UINT64_MAX, remainder n.
 * rem_out may be NULL. */
uint64_t fixp_udivmod64(uint64_t n, uint64_t d, uint64_t *rem_out);

/* Signed: the quotient truncated toward zero, the remainder with the dividend's sign, as C's / and % on
 * int64_t; d != 0 and not INT64_MIN / -1 (undefined in C too). rem_out may be NULL. */
int64_t fixp_sdivmod64(int64_t n, int64_t d, int64_t *rem_out);

/* Round-to-nearest signed 64-bit division (half away from zero); d != 0. */
static inline int64_t q16_div_round64(int64_t n, int64_t d)
{
    int64_t r;
    int64_t q = fixp_sdivmod64(n, d, &r);
    /* |2r| >= |d| -> round the quotient away from zero */
    int64_t ar = r < 0 ? -r : r;
    int64_t ad = d < 0 ? -d : d;
    if (2 * ar >= ad) q += ((n < 0) == (d < 0)) ? 1 : -1;
    return q;
}

/* Division a / b with rounding and saturation.
 * Scaling and overflow: Q16.16 / Q16.16 -> Q16.16; numerator a * 2^16 held in int64 (|a*2^16| < 2^47),
 * quotient rounded to nearest (half away from zero), saturated to int32. b == 0 saturates to
 * Q16_MAX (a >= 0) or Q16_MIN (a < 0). */
static inline q16_t q16_div(q16_t a, q16_t b)
{
    if (b == 0) return a >= 0 ? Q16_MAX : Q16_MIN;
    return q16_sat32(q16_div_round64((int64_t)a * 65536, (int64_t)b));
}

/* Convert a value with from_bits fractional bits to to_bits fractional bits (0..30 each).
 * Scaling and overflow: int32 in, int64 intermediate, rounded to nearest (half toward +infinity) when
 * bits are dropped, saturated to int32. */
static inline int32_t q_convert(int32_t v, unsigned from_bits, unsigned to_bits)
{
    if (to_bits >= from_bits) {
        return q16_sat32((int64_t)v * ((int64_t)1 << (to_bits - from_bits)));
    }
    unsigned sh = from_bits - to_bits;
    return q16_sat32(((int64_t)v + ((int64_t)1 << (sh - 1))) >> sh);
}

/* Q16.16 signal to a Q-table entry with frac_bits fractional bits (default 12: Q3.12).
 * Scaling and overflow: Q16.16 in -> int16 Qx.frac_bits out, rounded, saturated to [-32768, 32767]. */
static inline int16_t q16_to_entry(q16_t v, unsigned frac_bits)
{
    return q16_sat16(q_convert(v, Q16_FRAC_BITS, frac_bits));
}

/* Q-table entry with frac_bits fractional bits to Q16.16 (exact for frac_bits <= 16; 0..16 supported). */
static inline q16_t q16_from_entry(int16_t e, unsigned frac_bits)
{
    return q_convert((int32_t)e, frac_bits, Q16_FRAC_BITS);
}

/* Wrap an angle to (-pi, pi].
 * Scaling and overflow: Q16.16 rad in and out; remainder modulo Q16_TWO_PI in int64, never saturates.
 * The interval is (-Q16_PI, Q16_PI] in LSB exactly: -Q16_PI maps to +Q16_PI. */
static inline q16_t q16_wrap_pi(q16_t a)
{
    int64_t r = (int64_t)a % (int64_t)Q16_TWO_PI; /* r in (-2pi, 2pi) */
    if (r > Q16_PI) r -= Q16_TWO_PI;
    else if (r <= -Q16_PI) r += Q16_TWO_PI;
    return (q16_t)r;
}

/* pi in Q2.30 (3.14159265 * 2^30 = 3373259426.13) and pi/2 (1686629713.07), for q16_sin / q16_cos. */
#define Q30_PI ((int64_t)3373259426LL)
#define Q30_HALF_PI ((int64_t)1686629713LL)

/* Sine of an angle x in Q2.30 held in int64 (|x| < 2^46), Q16.16 result in [-1, 1] (firmware/core/fixp.c:
 * one copy in the image, not one per file that uses it). */
q16_t q16_sin_q30(int64_t x);

/* Sine of a Q16.16 angle [rad] (any value), Q16.16 result. The Q16.16 input is taken to Q2.30 exactly.
 * MAX ERROR vs libm sin(raw / 65536.0) on the same input: <= 1 LSB (1.53e-5): the final rounding (0.5 LSB)
 * plus truncation, the pi constant and Q2.30 roundings (< 0.01 LSB); tests/c/test_fixp.c sweeps every
 * 7th raw value of (-2pi, 2pi) and random values over the whole range and asserts <= 1 LSB. */
static inline q16_t q16_sin(q16_t a)
{
    return q16_sin_q30((int64_t)a * 16384);
}

/* Cosine of a Q16.16 angle: sin(a + pi/2) with pi/2 added in Q2.30. Same bound, <= 1 LSB vs libm cos. */
static inline q16_t q16_cos(q16_t a)
{
    return q16_sin_q30((int64_t)a * 16384 + Q30_HALF_PI);
}

#endif /* MFLC_FIXP_H */
