/* test_crc32.c - CRC-32 check value, incremental use, and agreement with a bitwise reference. */
#include <string.h>

#include "check.h"
#include "crc32.h"

/* Bit-at-a-time reference (the definition: reflected, poly 0xEDB88320, init/xorout 0xFFFFFFFF). */
static uint32_t crc_ref(const uint8_t *p, size_t n)
{
    uint32_t c = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) {
        c ^= p[i];
        for (int k = 0; k < 8; k++) c = (c >> 1) ^ ((c & 1u) ? 0xEDB88320u : 0u);
    }
    return c ^ 0xFFFFFFFFu;
}

static void test_vectors(void)
{
    CHECK_EQ(crc32_compute("123456789", 9), 0xCBF43926u);
    CHECK_EQ(crc32_compute("", 0), 0u);
    CHECK_EQ(crc32_compute("a", 1), 0xE8B7BE43u);
    CHECK_EQ(crc32_compute("The quick brown fox jumps over the lazy dog", 43), 0x414FA339u);
}

static void test_incremental(void)
{
    const char *s = "123456789";
    for (size_t cut = 0; cut <= 9; cut++) {
        uint32_t c = crc32_update(0u, s, cut);
        c = crc32_update(c, s + cut, 9 - cut);
        CHECK_EQ(c, 0xCBF43926u);
    }
}

static void test_reference(void)
{
    uint8_t buf[1024];
    uint32_t x = 12345u;
    for (size_t i = 0; i < sizeof buf; i++) {
        x = x * 1103515245u + 12345u;
        buf[i] = (uint8_t)(x >> 24);
    }
    for (size_t n = 0; n <= sizeof buf; n += 37) CHECK_EQ(crc32_compute(buf, n), crc_ref(buf, n));
}

int main(void)
{
    RUN_TEST(test_vectors);
    RUN_TEST(test_incremental);
    RUN_TEST(test_reference);
    return CHECK_DONE();
}
