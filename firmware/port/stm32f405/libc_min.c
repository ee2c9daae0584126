/* libc_min.c - the four functions GCC may call even in freestanding code (the image links -nostdlib).
 *
 * memcpy and memset work a word at a time (memset 32 bytes per pass with store-multiples, memcpy 16) once
 * the destination is aligned: the application clears and copies whole message unions (hundreds of bytes)
 * on every control tick, and a byte loop made them the largest item of the per-tick instruction count
 * (docs/BENCHMARKS.md). memmove and
 * memcmp stay byte loops. This file is built with -fno-tree-loop-distribute-patterns so GCC does not turn
 * the loops back into calls to themselves.
 */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

void *memcpy(void *restrict dst, const void *restrict src, size_t n)
{
    uint8_t *d = dst;
    const uint8_t *s = src;
    if (n >= 8u && (((uintptr_t)d ^ (uintptr_t)s) & 3u) == 0) {
        /* same alignment: bytes up to a word boundary, then words */
        while (((uintptr_t)d & 3u) != 0) {
            *d++ = *s++;
            n--;
        }
        uint32_t *dw = (uint32_t *)(void *)d;
        const uint32_t *sw = (const uint32_t *)(const void *)s;
        for (; n >= 16u; n -= 16u, dw += 4, sw += 4) {
            uint32_t a = sw[0], b = sw[1], c = sw[2], e = sw[3];
            dw[0] = a;
            dw[1] = b;
            dw[2] = c;
            dw[3] = e;
        }
        for (; n >= 4u; n -= 4u)
            *dw++ = *sw++;
        d = (uint8_t *)dw;
        s = (const uint8_t *)sw;
    }
    while (n--)
        *d++ = *s++;
    return dst;
}

void *memmove(void *dst, const void *src, size_t n)
{
    uint8_t *d = dst;
    const uint8_t *s = src;
    if (d == s || n == 0)
        return dst;
    if (d < s) {
        while (n--)
            *d++ = *s++;
    } else {
        d += n;
        s += n;
        while (n--)
            *--d = *--s;
    }
    return dst;
}

void *memset(void *dst, int c, size_t n)
{
    uint8_t *d = dst;
    if (n >= 8u) {
        while (((uintptr_t)d & 3u) != 0) {
            *d++ = (uint8_t)c;
            n--;
        }
        uint32_t w = 0x01010101u * (uint8_t)c;
        uint32_t *dw = (uint32_t *)(void *)d;
#if defined(__thumb2__)
        /* 32 bytes per pass with two 4-register store-multiples (the unions cleared are ~0.5 KB) */
        if (n >= 32u) {
            register uint32_t w0 __asm__("r3") = w;
            register uint32_t w1 __asm__("r4") = w;
            register uint32_t w2 __asm__("r5") = w;
            register uint32_t w3 __asm__("r6") = w;
            do {
                __asm__ volatile("stmia %0!, {%1, %2, %3, %4}\n\t"
                                 "stmia %0!, {%1, %2, %3, %4}"
                                 : "+r"(dw)
                                 : "r"(w0), "r"(w1), "r"(w2), "r"(w3)
                                 : "memory");
                n -= 32u;
            } while (n >= 32u);
        }
#endif
        for (; n >= 16u; n -= 16u, dw += 4) {
            dw[0] = w;
            dw[1] = w;
            dw[2] = w;
            dw[3] = w;
        }
        for (; n >= 4u; n -= 4u)
            *dw++ = w;
        d = (uint8_t *)dw;
    }
    while (n--)
        *d++ = (uint8_t)c;
    return dst;
}

int memcmp(const void *a, const void *b, size_t n)
{
    const uint8_t *x = a, *y = b;
    for (; n; n--, x++, y++) {
        if (*x != *y)
            return *x < *y ? -1 : 1;
    }
    return 0;
}
