/* crc32.h - CRC-32 (IEEE 802.3 / zlib / PNG) with a 16-entry nibble table, incremental. */
#ifndef MFLC_CRC32_H
#define MFLC_CRC32_H

#include <stddef.h>
#include <stdint.h>

/* CRC-32: reflected, polynomial 0xEDB88320, init 0xFFFFFFFF, final xor 0xFFFFFFFF ("123456789" ->
 * 0xCBF43926). Same convention as zlib's crc32() and Python's zlib.crc32(): start with crc = 0 and pass
 * the previous result to continue, so crc32_update(crc32_update(0, a), b) == CRC of a followed by b.
 * The init/xorout are applied inside. Flash cost: a 64-byte table. */
uint32_t crc32_update(uint32_t crc, const void *buf, size_t len);

/* CRC-32 of one buffer (crc32_update(0, buf, len)). */
uint32_t crc32_compute(const void *buf, size_t len);

#endif /* MFLC_CRC32_H */
