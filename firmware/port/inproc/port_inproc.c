/* port_inproc.c - the firmware application as a shared library inside the host process (connection "inproc").
 *
 * The same application and core as the native process (firmware/app, firmware/core, the POSIX board id), with
 * the link as two byte buffers instead of a pipe: the host hands received bytes to mflc_inproc_feed() (which runs
 * app_feed: deframing, dispatch, the lockstep tick, the replies) and takes what the firmware wrote with
 * mflc_inproc_take(). Lockstep then costs no process switch per tick; what is learned is the same, bit for bit,
 * because every protocol byte is still exchanged (tests/python/test_inproc.py). The 100 Hz timer is the host's
 * to drive (mflc_inproc_timer), as a main loop's port_tick_due() would.
 *
 * Several instances may live in one process (one per rig); calls on one instance are not reentrant, and the
 * instance being fed is the one port_link_write() appends to.
 */
#define _POSIX_C_SOURCE 200809L
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "app.h"
#include "port.h"

#define MFLC_INPROC_API __attribute__((visibility("default")))

typedef struct {
    app_t app;
    uint8_t *out;
    size_t out_len, out_cap;
    int overflow;
} inproc_t;

static inproc_t *cur; /* the instance whose app is running: port_link_write appends to it */

void port_init(void) {}

size_t port_link_read(uint8_t *buf, size_t cap)
{
    (void)buf;
    (void)cap;
    return 0; /* bytes arrive through mflc_inproc_feed */
}

size_t port_link_peek(const uint8_t **data)
{
    *data = NULL;
    return 0; /* as port_link_read: the bytes are handed to app_feed directly */
}

void port_link_consume(size_t n) { (void)n; }

void port_link_errors(uint32_t *overruns, uint32_t *framing)
{
    *overruns = 0; /* buffers in memory: nothing is lost below the application */
    *framing = 0;
}

void port_watchdog_feed(void) {}

uint8_t port_reset_cause(void) { return PORT_RESET_POWER_ON; /* every instance starts fresh, as a process */ }

bool port_boot_report(unsigned index, uint8_t *severity, uint16_t *code, char *text, size_t cap)
{
    (void)index;
    (void)severity;
    (void)code;
    (void)text;
    (void)cap;
    return false; /* nothing to report, as the POSIX port */
}

void port_link_write(const uint8_t *buf, size_t len)
{
    inproc_t *h = cur;
    if (h == NULL)
        return;
    if (h->out_len + len > h->out_cap) {
        size_t cap = h->out_cap ? h->out_cap : 4096;
        while (cap < h->out_len + len)
            cap *= 2;
        uint8_t *p = realloc(h->out, cap);
        if (p == NULL) {
            h->overflow = 1; /* the host sees a gap in the stream, as on a line that lost bytes */
            return;
        }
        h->out = p;
        h->out_cap = cap;
    }
    memcpy(h->out + h->out_len, buf, len);
    h->out_len += len;
}

bool port_tick_due(void) { return false; }

uint32_t port_millis(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint32_t)((uint64_t)ts.tv_sec * 1000u + (uint64_t)ts.tv_nsec / 1000000u);
}

void port_idle(void) {}

uint8_t port_board(void) { return PORT_BOARD_POSIX; }

/* The in-process link is a byte stream (COBS frames); CAN runs through the native process's --bus. */
uint8_t port_link_kind(void) { return PORT_LINK_SERIAL; }

bool port_can_recv(port_can_frame_t *f)
{
    (void)f;
    return false;
}

bool port_can_send(const port_can_frame_t *f)
{
    (void)f;
    return false;
}

uint8_t port_can_node(void) { return 1u; }

void port_can_status(port_can_status_t *s) { *s = (port_can_status_t){0}; }

void port_exit(int code) { exit(code); }

/* A new instance, initialised as after reset; its first output is the leading frame delimiter app_run sends. */
MFLC_INPROC_API void *mflc_inproc_new(void)
{
    inproc_t *h = calloc(1, sizeof *h);
    if (h == NULL)
        return NULL;
    cur = h;
    app_init(&h->app);
    static const uint8_t zero = 0;
    port_link_write(&zero, 1);
    cur = NULL;
    return h;
}

MFLC_INPROC_API void mflc_inproc_free(void *p)
{
    inproc_t *h = p;
    if (h == NULL)
        return;
    free(h->out);
    free(h);
}

/* Received link bytes: decoded and handled now; returns the number of bytes waiting to be taken. */
MFLC_INPROC_API size_t mflc_inproc_feed(void *p, const uint8_t *bytes, size_t len)
{
    inproc_t *h = p;
    cur = h;
    app_feed(&h->app, bytes, len);
    cur = NULL;
    return h->out_len;
}

/* One elapsed 100 Hz timer period (free-running ticks, the failsafe's clock bound). */
MFLC_INPROC_API size_t mflc_inproc_timer(void *p)
{
    inproc_t *h = p;
    cur = h;
    app_timer_tick(&h->app);
    cur = NULL;
    return h->out_len;
}

/* Moves up to cap written bytes into buf; returns how many (the rest stays for the next call). */
MFLC_INPROC_API size_t mflc_inproc_take(void *p, uint8_t *buf, size_t cap)
{
    inproc_t *h = p;
    size_t n = h->out_len < cap ? h->out_len : cap;
    memcpy(buf, h->out, n);
    memmove(h->out, h->out + n, h->out_len - n);
    h->out_len -= n;
    return n;
}

/* 1 once output was lost for want of memory (then cleared). */
MFLC_INPROC_API int mflc_inproc_overflowed(void *p)
{
    inproc_t *h = p;
    int o = h->overflow;
    h->overflow = 0;
    return o;
}
