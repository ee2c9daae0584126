/* semihost.h - ARM semihosting calls used by the STM32F405 port (exit with a status, debug text).
 *
 * Semihosting is a BKPT 0xAB trapped by a debugger or by QEMU (-semihosting-config enable=on). On a
 * board with no debugger attached the BKPT escalates to HardFault; the port's HardFault handler
 * recognises that case, skips the instruction and returns -1, so the same image is safe everywhere.
 */
#ifndef MFLC_SEMIHOST_H
#define MFLC_SEMIHOST_H

#include <stdint.h>

/* One semihosting operation: r0 = op, r1 = arg (a value or the address of its parameter block); returns r0
 * (-1 when trapped without a host). */
int32_t semihost_call(int32_t op, uintptr_t arg);

/* Write a NUL-terminated string to the host's console (SYS_WRITE0); no-op without a host. */
void semihost_write0(const char *s);

/* Write "<label>0x<hex>\n" (helper for fault reports). */
void semihost_write_hex(const char *label, uint32_t value);

/* Stop the program with a status code (SYS_EXIT_EXTENDED, then SYS_EXIT); returns only without a host. */
void semihost_exit(int code);

/* Set by the HardFault handler when a semihosting call trapped without a host; later calls are skipped. */
extern volatile uint8_t semihost_absent;

#endif /* MFLC_SEMIHOST_H */
