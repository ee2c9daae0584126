/* fake_port.h - port.h for host tests and the fuzzer of the application layer: the link is two buffers, the
 * clock is a counter the test advances. */
#ifndef MFLC_FAKE_PORT_H
#define MFLC_FAKE_PORT_H

#include <stddef.h>
#include <stdint.h>

#include "frame.h"

/* Everything the app wrote since the last fake_take(), and its length. */
extern uint8_t fake_out[1 << 16];
extern size_t fake_out_len;
/* Set when the app wrote more than fake_out holds (the oldest bytes are kept). */
extern int fake_out_overflow;

/* Decodes what the app wrote into msgs[0..cap) (every frame, v1-framed ones included: v1[i] set); returns the
 * count and empties the buffer. */
size_t fake_take(mflc_msg_t *msgs, uint8_t *v1, size_t cap);

/* Empties the buffer. */
void fake_clear(void);

#include "can.h"
#include "port.h"
/* What port_can_status() reports. */
extern port_can_status_t fake_can_status;
/* CAN frames the app sent through port_can_send() since the last fake_can_clear(). */
extern mflc_can_frame_t fake_can_out[4096];
extern size_t fake_can_out_len;
void fake_can_clear(void);
/* Reassembles fake_can_out as the host would (node `node`) into msgs[0..cap); returns the count, clears. */
size_t fake_can_take(mflc_msg_t *msgs, size_t cap, uint8_t node);
/* What the fake port reports: link receive errors (port_link_errors), the reset cause (port_reset_cause) and
 * one start-up report (port_boot_report index 0) when fake_boot_text is not NULL. */
extern uint32_t fake_link_overruns, fake_link_framing;
extern uint8_t fake_reset_cause;
extern const char *fake_boot_text;

#endif /* MFLC_FAKE_PORT_H */
