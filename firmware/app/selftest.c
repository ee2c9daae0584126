/* selftest.c - port self-test application: exercises port.h over the link (tests/python/test_ports.py).
 *
 * Protocol (one command byte, then its argument; replies are little-endian):
 *   boot        -> 'R'                      (sent once after port_init(): the link is up)
 *   'T'         -> uint32 tick count         (periods counted through port_tick_due())
 *   'M'         -> uint32 port_millis()
 *   'B'         -> uint8  port_board()
 *   'E' b       -> b                         (echo)
 *   'Q' code    -> port_exit(code)
 *   'C'         -> uint32 checksum of initialised .data and MFLC_CCM objects (0x88487766 when
 *                  start-up copied them correctly)
 *   'F'         -> executes a trap instruction (on the MCU: the fault handler records it and resets)
 *   'W'         -> uint8 port_reset_cause() + the port's reset report: uint8 length + text
 *   'S'         -> stalls the main loop with interrupts on (on the MCU: the port's watchdog resets)
 *   other       -> '?'
 * The loop feeds the port's watchdog on every pass.
 */
#include <stdint.h>

#include "port.h"
#include "port_attr.h"

void app_run(void);

/* start-up must copy these from flash (.data, .ccmram) and zero the table */
static MFLC_CCM uint32_t ccm_init[2] = {0x12345678u, 0x9abcdef0u};
static MFLC_CCM uint8_t ccm_table[4096];
static uint32_t data_init = 0x00c0ffeeu;

static uint32_t memory_checksum(void)
{
    uint32_t sum = ccm_init[0] ^ ccm_init[1] ^ data_init;
    for (size_t i = 0; i < sizeof ccm_table; i++)
        sum += ccm_table[i];
    return sum;
}

static void put_u32(uint32_t v)
{
    uint8_t b[4] = {(uint8_t)v, (uint8_t)(v >> 8), (uint8_t)(v >> 16), (uint8_t)(v >> 24)};
    port_link_write(b, sizeof b);
}

/* noinline: the reset and stall reports name the main loop by this symbol (tests, bench/insn_per_tick.py) */
__attribute__((noinline)) void app_run(void)
{
    uint32_t ticks = 0;
    uint8_t pending = 0; /* command waiting for its argument byte, 0 if none */
    const uint8_t ready = 'R';
    port_link_write(&ready, 1);

    for (;;) {
        port_watchdog_feed();
        while (port_tick_due())
            ticks++;
        uint8_t buf[64];
        size_t n = port_link_read(buf, sizeof buf);
        if (n == 0) {
            port_idle();
            continue;
        }
        for (size_t i = 0; i < n; i++) {
            uint8_t c = buf[i];
            if (pending == 'E') {
                port_link_write(&c, 1);
                pending = 0;
            } else if (pending == 'Q') {
                port_exit(c);
            } else if (c == 'E' || c == 'Q') {
                pending = c;
            } else if (c == 'T') {
                while (port_tick_due())
                    ticks++;
                put_u32(ticks);
            } else if (c == 'M') {
                put_u32(port_millis());
            } else if (c == 'C') {
                put_u32(memory_checksum());
            } else if (c == 'F') {
                __builtin_trap();
            } else if (c == 'S') {
                for (volatile uint32_t spin = 0;; spin++) {
                    /* a hang with interrupts on: only the watchdog gets out of here */
                }
            } else if (c == 'W') {
                char text[64];
                uint8_t sev, len = 0;
                uint16_t code;
                if (port_boot_report(0, &sev, &code, text, sizeof text)) {
                    while (len < sizeof text && text[len] != 0)
                        len++;
                }
                uint8_t hdr[2] = {port_reset_cause(), len};
                port_link_write(hdr, sizeof hdr);
                port_link_write((const uint8_t *)text, len);
            } else if (c == 'B') {
                uint8_t b = port_board();
                port_link_write(&b, 1);
            } else {
                const uint8_t q = '?';
                port_link_write(&q, 1);
            }
        }
    }
}
