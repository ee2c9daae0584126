/* semihost.c - ARM semihosting (AArch32 numbering) for exit codes and debug text. */
#include "semihost.h"

#define SYS_WRITE0         0x04
#define SYS_EXIT           0x18
#define SYS_EXIT_EXTENDED  0x20
#define ADP_STOPPED_APPLICATION_EXIT 0x20026u
#define ADP_STOPPED_RUNTIME_ERROR    0x20023u

volatile uint8_t semihost_absent;

/* r0 = operation, r1 = argument (pointer or value); result in r0 (-1 when trapped without a host). */
int32_t semihost_call(int32_t op, uintptr_t arg)
{
    register int32_t r0 __asm__("r0") = op;
    register uintptr_t r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

void semihost_write0(const char *s)
{
    if (!semihost_absent)
        (void)semihost_call(SYS_WRITE0, (uintptr_t)s);
}

void semihost_write_hex(const char *label, uint32_t value)
{
    static const char digits[] = "0123456789abcdef";
    char buf[12];
    buf[0] = '0';
    buf[1] = 'x';
    for (int i = 0; i < 8; i++)
        buf[2 + i] = digits[(value >> (28 - 4 * i)) & 0xFu];
    buf[10] = '\n';
    buf[11] = '\0';
    semihost_write0(label);
    semihost_write0(buf);
}

void semihost_exit(int code)
{
    if (semihost_absent)
        return;
    /* SYS_EXIT_EXTENDED takes a block {reason, subcode}: the only AArch32 call that carries a status. */
    volatile uint32_t block[2] = {ADP_STOPPED_APPLICATION_EXIT, (uint32_t)code};
    (void)semihost_call(SYS_EXIT_EXTENDED, (uintptr_t)block);
    /* Hosts without the extension: plain SYS_EXIT, status reduced to success / failure. */
    (void)semihost_call(SYS_EXIT, code == 0 ? ADP_STOPPED_APPLICATION_EXIT : ADP_STOPPED_RUNTIME_ERROR);
}
