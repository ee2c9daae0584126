/* slcan_link.h - a port's CAN frames as an SLCAN line over its byte link (port_link_read / port_link_write), for
 * the ports that have no CAN controller to give (the native process on a pty, the STM32 image in QEMU on its
 * USART): python-can's `slcan` interface then drives the firmware as if through a USB-CAN adaptor. */
#ifndef MFLC_SLCAN_LINK_H
#define MFLC_SLCAN_LINK_H

#include <stdbool.h>

#include "port.h"
#include "slcan.h"

/* The line's state and counters (for tests and diagnostics). */
const mflc_slcan_t *slcan_link_state(void);

/* port_can_status over SLCAN: error active with both counters 0 (there is no controller), the lines refused
 * (malformed, too long, CAN FD) as lost. */
void slcan_link_status(port_can_status_t *s);

/* port_can_recv over SLCAN: reads the byte link, answers commands, returns the next frame. */
bool slcan_link_recv(port_can_frame_t *f);

/* port_can_send over SLCAN: queues the frame's line; queued lines are written at the next slcan_link_recv() (the
 * main loop calls it before it idles) or when the queue is full. */
bool slcan_link_send(const port_can_frame_t *f);

#endif /* MFLC_SLCAN_LINK_H */
