/* crc32.c - CRC-32 IEEE 802.3 (reflected, poly 0xEDB88320), 4 bits per table step. */
#include "crc32.h"

/* T[n] = CRC of the nibble n shifted through 4 reflected steps of poly 0xEDB88320. */
static const uint32_t crc32_nibble[16] = {
    0x00000000u, 0x1DB71064u, 0x3B6E20C8u, 0x26D930ACu, 0x76DC4190u, 0x6B6B51F4u, 0x4DB26158u, 0x5005713Cu,
    0xEDB88320u, 0xF00F9344u, 0xD6D6A3E8u, 0xCB61B38Cu, 0x9B64C2B0u, 0x86D3D2D4u, 0xA00AE278u, 0xBDBDF21Cu,
};

/* CRC-32 continuation over len bytes (zlib convention, see crc32.h). */
uint32_t crc32_update(uint32_t crc, const void *buf, size_t len)
{
    const uint8_t *p = (const uint8_t *)buf;
    uint32_t c = crc ^ 0xFFFFFFFFu;
    for (size_t i = 0; i < len; i++) {
        c ^= p[i];
        c = (c >> 4) ^ crc32_nibble[c & 0x0Fu]; /* low nibble first: the CRC is reflected */
        c = (c >> 4) ^ crc32_nibble[c & 0x0Fu];
    }
    return c ^ 0xFFFFFFFFu;
}

/* CRC-32 of one buffer. */
uint32_t crc32_compute(const void *buf, size_t len)
{
    return crc32_update(0u, buf, len);
}
