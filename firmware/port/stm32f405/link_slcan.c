/* link_slcan.c - the STM32F405 image whose link is a CAN bus in SLCAN lines on the board's link USART (mflc_fw_slcan.elf): the
 * firmware's CAN layer runs in QEMU (which has no bxCAN model), and on a board a USB-serial cable stands in for
 * a CAN adaptor. MFLC_CAN_NODE (default 1) is the node. */
#include "port.h"

#include "slcan_link.h"

/* port_internal.h: the end of an SLCAN line wakes the main loop (the byte interrupts of link_usart.c) */
extern const uint8_t port_link_wake_byte;
const uint8_t port_link_wake_byte = (uint8_t)'\r';

#ifndef MFLC_CAN_NODE
#define MFLC_CAN_NODE 1u
#endif

uint8_t port_link_kind(void)
{
    return PORT_LINK_CAN;
}

bool port_can_recv(port_can_frame_t *f)
{
    return slcan_link_recv(f);
}

bool port_can_send(const port_can_frame_t *f)
{
    return slcan_link_send(f);
}

uint8_t port_can_node(void)
{
    return MFLC_CAN_NODE;
}

void port_can_status(port_can_status_t *s)
{
    slcan_link_status(s);
}
