/* slcan_link.c - CAN frames as SLCAN lines over the port's byte link (see slcan_link.h). */
#include "slcan_link.h"

#include <string.h>

static mflc_slcan_t g_slcan;
static bool g_ready;
static uint8_t g_buf[64];
static size_t g_len, g_pos;
/* Lines to send, written in one go: the frames of a message (and its replies) reach the host in one write,
 * which wakes it once. Flushed when full and at every slcan_link_recv(), which the main loop calls before it
 * idles. */
static uint8_t g_out[256];
static size_t g_out_len;

static void flush_out(void)
{
    if (g_out_len) {
        port_link_write(g_out, g_out_len);
        g_out_len = 0;
    }
}

const mflc_slcan_t *slcan_link_state(void)
{
    return &g_slcan;
}

void slcan_link_status(port_can_status_t *s)
{
    *s = (port_can_status_t){.state = PORT_CAN_STATE_ACTIVE, .lost = g_slcan.malformed};
}

bool slcan_link_recv(port_can_frame_t *f)
{
    if (!g_ready) {
        mflc_slcan_init(&g_slcan);
        g_ready = true;
    }
    flush_out();
    for (;;) {
        if (g_pos == g_len) {
            g_len = port_link_read(g_buf, sizeof g_buf);
            g_pos = 0;
            if (g_len == 0u) {
                return false;
            }
        }
        mflc_can_frame_t cf;
        int ev = mflc_slcan_push(&g_slcan, g_buf[g_pos++], &cf);
        if (ev == MFLC_SLCAN_COMMAND || ev == MFLC_SLCAN_ERROR) {
            if (g_slcan.reply_len) {
                flush_out(); /* in order after any frame lines */
                port_link_write((const uint8_t *)g_slcan.reply, g_slcan.reply_len);
            }
        } else if (ev == MFLC_SLCAN_FRAME) {
            f->id = cf.id;
            f->len = cf.len;
            f->flags = (uint8_t)((cf.ext ? PORT_CAN_EXT : 0u) | (cf.rtr ? PORT_CAN_RTR : 0u));
            memcpy(f->data, cf.data, sizeof f->data);
            return true;
        }
    }
}

bool slcan_link_send(const port_can_frame_t *f)
{
    mflc_can_frame_t cf;
    char line[MFLC_SLCAN_FRAME_MAX + 10u];
    cf.id = f->id;
    cf.len = f->len;
    cf.ext = (f->flags & PORT_CAN_EXT) != 0u;
    cf.rtr = (f->flags & PORT_CAN_RTR) != 0u;
    memcpy(cf.data, f->data, sizeof cf.data);
    size_t n = mflc_slcan_format(&cf, line, sizeof line);
    if (n == 0u) {
        return false;
    }
    if (g_out_len + n > sizeof g_out) {
        flush_out();
    }
    memcpy(g_out + g_out_len, line, n);
    g_out_len += n;
    return true;
}
