/* port.h - the whole hardware contract: the only header a port implements.
 *
 * The core (firmware/core) and the application (firmware/app) never include a vendor header; they call
 * only these functions. A port lives in firmware/port/<name>/ and provides main(), which calls
 * port_init() and then app_run() (firmware/app/app.h).
 */
#ifndef MFLC_PORT_H
#define MFLC_PORT_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#if !defined(MFLC_PORT_POSIX) && !defined(MFLC_PORT_STM32F405)
#error "unknown port: define MFLC_PORT_POSIX or MFLC_PORT_STM32F405 (see firmware/port/)"
#endif

/* Board identity reported in the handshake (protocol/PROTOCOL.md, HELLO_ACK.board). */
enum port_board {
    PORT_BOARD_POSIX = 1,      /* native process */
    PORT_BOARD_STM32F405 = 2,  /* STM32F405 board or qemu-system-arm -M netduinoplus2 */
};

/* Bring up the link and the 100 Hz timer. Never blocks on clock-ready bits. */
void port_init(void);

/* Copy up to cap received link bytes into buf without blocking; returns how many were copied (0: none). */
size_t port_link_read(uint8_t *buf, size_t cap);

/* Queue len bytes for transmission on the link; blocks until all are queued. */
void port_link_write(const uint8_t *buf, size_t len);

/* True once per elapsed 10 ms period of the port's timer since the last call (free-running mode). */
bool port_tick_due(void);

/* Milliseconds since port_init(), wrapping. */
uint32_t port_millis(void);

/* Sleep until a link byte or a timer event may be pending (WFI on the MCU, poll() on POSIX). */
void port_idle(void);

/* Which board this is (enum port_board). */
uint8_t port_board(void);

/* End the program with a status code (process exit; semihosting exit on the MCU, where supported). */
void port_exit(int code);

#endif /* MFLC_PORT_H */
