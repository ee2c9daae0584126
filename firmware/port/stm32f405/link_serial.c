/* link_serial.c - the STM32F405 image whose link is USART1 carrying COBS frames (mflc_fw.elf). */
#include "port.h"

#include <stdint.h>

/* port_internal.h: the COBS frame delimiter wakes the main loop */
extern const uint8_t port_link_wake_byte;
const uint8_t port_link_wake_byte = 0x00u;

uint8_t port_link_kind(void)
{
    return PORT_LINK_SERIAL;
}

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

uint8_t port_can_node(void)
{
    return 1;
}

void port_can_status(port_can_status_t *s)
{
    *s = (port_can_status_t){0};
}
