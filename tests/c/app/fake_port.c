/* fake_port.c - port.h for host tests and the application fuzzer (fake_port.h). */
#include "fake_port.h"

#include <stdlib.h>
#include <string.h>

#include "port.h"

uint8_t fake_out[1 << 16];
size_t fake_out_len;
int fake_out_overflow;

void port_init(void) {}

size_t port_link_read(uint8_t *buf, size_t cap)
{
    (void)buf;
    (void)cap;
    return 0;
}

void port_link_write(const uint8_t *buf, size_t len)
{
    if (fake_out_len + len > sizeof fake_out) {
        fake_out_overflow = 1;
        fake_out_len = 0;
    }
    if (len <= sizeof fake_out) {
        memcpy(fake_out + fake_out_len, buf, len);
        fake_out_len += len;
    }
}

size_t port_link_peek(const uint8_t **data)
{
    *data = NULL;
    return 0; /* the tests feed bytes through app_feed() */
}

void port_link_consume(size_t n) { (void)n; }

uint32_t fake_link_overruns, fake_link_framing;
uint8_t fake_reset_cause = PORT_RESET_POWER_ON;
const char *fake_boot_text;

void port_link_errors(uint32_t *overruns, uint32_t *framing)
{
    *overruns = fake_link_overruns;
    *framing = fake_link_framing;
}

void port_watchdog_feed(void) {}
uint8_t port_reset_cause(void) { return fake_reset_cause; }

bool port_boot_report(unsigned index, uint8_t *severity, uint16_t *code, char *text, size_t cap)
{
    if (index != 0u || fake_boot_text == NULL || cap == 0u) {
        return false;
    }
    *severity = MFLC_SEVERITY_CRITICAL;
    *code = MFLC_EVENT_RESET;
    size_t n = strlen(fake_boot_text);
    n = n < cap - 1u ? n : cap - 1u;
    memcpy(text, fake_boot_text, n);
    text[n] = 0;
    return true;
}

bool port_tick_due(void) { return false; }
uint32_t port_millis(void) { return 0; }
void port_idle(void) {}
uint8_t port_board(void) { return PORT_BOARD_POSIX; }
uint8_t port_link_kind(void) { return PORT_LINK_SERIAL; }
uint8_t port_can_node(void) { return 1; }
port_can_status_t fake_can_status;
void port_can_status(port_can_status_t *s) { *s = fake_can_status; }
bool port_can_recv(port_can_frame_t *f)
{
    (void)f;
    return false;
}

mflc_can_frame_t fake_can_out[4096];
size_t fake_can_out_len;

bool port_can_send(const port_can_frame_t *f)
{
    if (fake_can_out_len >= sizeof fake_can_out / sizeof fake_can_out[0]) {
        return false;
    }
    mflc_can_frame_t *c = &fake_can_out[fake_can_out_len++];
    c->id = f->id;
    c->len = f->len;
    c->ext = (f->flags & PORT_CAN_EXT) != 0u;
    c->rtr = (f->flags & PORT_CAN_RTR) != 0u;
    memcpy(c->data, f->data, sizeof c->data);
    return true;
}

void fake_can_clear(void) { fake_can_out_len = 0; }

size_t fake_can_take(mflc_msg_t *msgs, size_t cap, uint8_t node)
{
    static mflc_can_rx_t rx;
    static mflc_msg_t m;
    mflc_can_rx_init(&rx, node);
    size_t n = 0;
    for (size_t i = 0; i < fake_can_out_len; i++) {
        if (mflc_can_rx_push(&rx, &fake_can_out[i], 0, &m) == 1 && n < cap) {
            msgs[n++] = m;
        }
    }
    fake_can_clear();
    return n;
}
void port_exit(int code) { exit(code); }

void fake_clear(void)
{
    fake_out_len = 0;
    fake_out_overflow = 0;
}

size_t fake_take(mflc_msg_t *msgs, uint8_t *v1, size_t cap)
{
    static mflc_deframer_t d;
    static mflc_msg_t m;
    mflc_deframer_init(&d);
    size_t n = 0;
    for (size_t i = 0; i < fake_out_len; i++) {
        if (mflc_deframer_push(&d, fake_out[i], &m) == 1 && n < cap) {
            msgs[n] = m;
            if (v1) {
                v1[n] = d.last_v1;
            }
            n++;
        }
    }
    fake_clear();
    return n;
}
