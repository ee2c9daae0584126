/* link_semihost.c - the link of the QEMU test image mflc_fw_semihost.elf: whole blocks through ARM semihosting.
 *
 * QEMU's USART model takes one received byte per pass of its main loop (about 14 us a byte here, whatever the
 * guest does: docs/BENCHMARKS.md), which bounds a lockstep exchange with the USART image. This image reads and
 * writes the link through semihosting instead: SYS_READ and SYS_WRITE on two host files that QEMU opens for the
 * guest in its working directory, "link.in" (host to firmware) and "link.out" (firmware to host), named pipes
 * that mflc.link.firmware_proc creates (connection string qemu-semihost). A read takes whatever the host has
 * written, a frame or several, in one trap.
 *
 * Test-only, QEMU-only: semihosting needs a debugger or an emulator (on a bare board each call faults), and
 * SYS_READ blocks the emulated processor until the host writes. While it waits no instruction runs, so under
 * -icount no virtual time passes and the 100 Hz timer does not advance: the image serves lockstep (the host
 * paces every tick), not the free-running 100 Hz mode. Everything above port.h (the application, the core, the
 * deframer) is the USART image's, so it learns the same tables bit for bit (tests/python/test_qemu_lockstep.py).
 */
#include <string.h>

#include "port_internal.h"
#include "semihost.h"

#define SYS_OPEN 0x01
#define SYS_WRITE 0x05
#define SYS_READ 0x06
#define MODE_RB 1 /* fopen modes of SYS_OPEN: "rb", "wb" */
#define MODE_WB 5
#define RX_BUF 1024u
#define TX_BUF 1024u

volatile uint8_t port_wake;

static int32_t fd_in = -1, fd_out = -1;
static uint8_t rx_buf[RX_BUF];
static uint32_t rx_head, rx_tail; /* unconsumed bytes: rx_buf[rx_tail .. rx_head) */
static uint8_t tx_buf[TX_BUF];
static uint32_t tx_len;

static int32_t sh_open(const char *name, uint32_t mode)
{
    uint32_t block[3] = {(uint32_t)(uintptr_t)name, mode, (uint32_t)strlen(name)};
    return semihost_call(SYS_OPEN, (uintptr_t)block);
}

/* Writes len bytes (SYS_WRITE returns how many were not written; a pipe takes them all or blocks). */
static void sh_write(const uint8_t *buf, uint32_t len)
{
    while (len > 0u && fd_out >= 0) {
        uint32_t block[3] = {(uint32_t)fd_out, (uint32_t)(uintptr_t)buf, len};
        int32_t left = semihost_call(SYS_WRITE, (uintptr_t)block);
        if (left < 0 || (uint32_t)left >= len) {
            return; /* the host end is gone: nothing to do but drop */
        }
        buf += len - (uint32_t)left;
        len = (uint32_t)left;
    }
}

void link_init(uint32_t pclk_hz)
{
    (void)pclk_hz;
    rx_head = rx_tail = tx_len = 0;
    port_wake = 0;
    fd_in = sh_open("link.in", MODE_RB);
    fd_out = sh_open("link.out", MODE_WB);
}

static void flush_tx(void)
{
    if (tx_len) {
        sh_write(tx_buf, tx_len);
        tx_len = 0;
    }
}

void port_link_write(const uint8_t *buf, size_t len)
{
    if (len > TX_BUF - tx_len) {
        flush_tx();
        if (len > TX_BUF) {
            sh_write(buf, (uint32_t)len);
            return;
        }
    }
    memcpy(&tx_buf[tx_len], buf, len);
    tx_len += (uint32_t)len;
}

/* Called by port_idle() instead of WFI: sends what is queued, then waits in SYS_READ until the host writes. */
void link_semihost_wait(void)
{
    flush_tx();
    if (rx_tail == rx_head) {
        rx_head = rx_tail = 0;
    } else if (rx_tail > 0u) {
        memmove(rx_buf, &rx_buf[rx_tail], rx_head - rx_tail);
        rx_head -= rx_tail;
        rx_tail = 0;
    }
    uint32_t room = RX_BUF - rx_head;
    if (room == 0u || fd_in < 0) {
        port_wake = 1;
        return;
    }
    uint32_t block[3] = {(uint32_t)fd_in, (uint32_t)(uintptr_t)&rx_buf[rx_head], room};
    int32_t left = semihost_call(SYS_READ, (uintptr_t)block);
    if (left >= 0 && (uint32_t)left < room) {
        rx_head += room - (uint32_t)left;
    }
    port_wake = 1;
}

size_t port_link_peek(const uint8_t **data)
{
    *data = &rx_buf[rx_tail];
    return rx_head - rx_tail;
}

void port_link_consume(size_t n)
{
    rx_tail += (uint32_t)n;
}

size_t port_link_read(uint8_t *buf, size_t cap)
{
    size_t n = rx_head - rx_tail;
    if (n > cap) {
        n = cap;
    }
    memcpy(buf, &rx_buf[rx_tail], n);
    rx_tail += (uint32_t)n;
    return n;
}

void port_link_errors(uint32_t *overruns, uint32_t *framing)
{
    *overruns = 0;
    *framing = 0;
}

void link_flush(void)
{
    flush_tx();
}

void link_write_polled(const uint8_t *buf, size_t len)
{
    flush_tx();
    sh_write(buf, (uint32_t)len);
}

void link_usart_isr(void)
{
    /* the vector table names it; this image never enables the USART */
}
