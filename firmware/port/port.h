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

/* The received bytes in place, without a copy: sets *data to the oldest pending bytes and returns how many
 * are contiguous there (0: none; more may follow at the next call). They stay valid, and port_link_peek()
 * keeps returning them, until port_link_consume(n) releases the first n of them. Do not mix with
 * port_link_read() on unconsumed bytes. */
size_t port_link_peek(const uint8_t **data);
void port_link_consume(size_t n);

/* Queue len bytes for transmission on the link and return: the bytes leave in the background (the MCU
 * transmits from a ring by interrupt or DMA). Blocks only while the transmit queue is full. */
void port_link_write(const uint8_t *buf, size_t len);

/* Receive errors of the link since boot: bytes lost to overruns (the line was faster than the port or
 * the receive ring was full) and bytes received with a framing or noise error. */
void port_link_errors(uint32_t *overruns, uint32_t *framing);

/* True once per elapsed 10 ms period of the port's timer since the last call (free-running mode). */
bool port_tick_due(void);

/* Milliseconds since port_init(), wrapping. */
uint32_t port_millis(void);

/* Sleep until a received frame or a timer event may be pending (WFI on the MCU, poll() on POSIX). The link
 * is framed with 0x00 delimiters (protocol/PROTOCOL.md): a port may sleep through the bytes of a frame and
 * wake at its delimiter (or when the line goes idle, or its receive ring is half full), so bytes without a
 * delimiter are picked up at the latest with the next 10 ms timer event (an SLCAN link: its lines end in '\r',
 * which is then the delimiter). May return early. */
void port_idle(void);

/* ---- CAN (protocol/PROTOCOL.md, "CAN mapping"; firmware/core/proto/can.h) ----
 * A port offers its link as a byte stream (serial: COBS frames) or as CAN frames, chosen at start (POSIX:
 * --bus; STM32F405: the build option MFLC_STM32_LINK). With PORT_LINK_CAN the application reads and writes CAN
 * frames only; port_link_read/port_link_write then belong to the port (an SLCAN line is built on them). */
enum port_link_kind {
    PORT_LINK_SERIAL = 0, /* COBS frames over port_link_read / port_link_write */
    PORT_LINK_CAN = 1,    /* CAN frames over port_can_recv / port_can_send */
};

/* Which link the application speaks (enum port_link_kind). */
uint8_t port_link_kind(void);

#define PORT_CAN_EXT 0x01u /* 29-bit identifier */
#define PORT_CAN_RTR 0x02u /* remote frame */

/* One classic CAN frame. */
typedef struct {
    uint32_t id;
    uint8_t len;   /* 0..8 */
    uint8_t flags; /* PORT_CAN_EXT | PORT_CAN_RTR */
    uint8_t data[8];
} port_can_frame_t;

/* The next received CAN frame into *f without blocking; false if none is pending. */
bool port_can_recv(port_can_frame_t *f);

/* Queues one CAN frame for transmission, blocking while the transmit queue is full; false if it cannot be sent
 * (bus-off, or not a CAN link). */
bool port_can_send(const port_can_frame_t *f);

/* This firmware's node on the bus (1..7; the low 3 bits of every identifier it sends and accepts). */
uint8_t port_can_node(void);

/* Fault confinement state of the CAN controller (ISO 11898-1), the values of the schema's enum can_state. */
enum port_can_state {
    PORT_CAN_STATE_NONE = 0,    /* not a CAN link */
    PORT_CAN_STATE_ACTIVE = 1,  /* error active (an SLCAN line, which has no controller, is always this) */
    PORT_CAN_STATE_WARNING = 2, /* an error counter at 96 or above */
    PORT_CAN_STATE_PASSIVE = 3, /* an error counter above 127 */
    PORT_CAN_STATE_BUS_OFF = 4, /* the transmit error counter passed 255 */
};

/* The CAN link's health for TELEMETRY: the controller's state and error counters, bus-off entries and frames
 * lost since boot (receive FIFO overruns, frames not sent in bus-off, SLCAN lines refused). All zero and state
 * NONE when the link is not CAN. */
typedef struct {
    uint8_t state; /* enum port_can_state */
    uint8_t tec;   /* transmit error counter */
    uint8_t rec;   /* receive error counter (127 at most while error passive) */
    uint32_t bus_offs;
    uint32_t lost;
} port_can_status_t;

void port_can_status(port_can_status_t *s);
/* The main loop is alive: called once per pass of app_run(). A port with a watchdog resets the processor
 * when the calls stop (the STM32F405: the main loop not run for 500 ms, or its independent watchdog). */
void port_watchdog_feed(void);

/* Why the processor started this time (same values as the schema's enum reset_cause). */
enum port_reset_cause {
    PORT_RESET_UNKNOWN = 0,   /* no reset flags (QEMU models none) */
    PORT_RESET_POWER_ON = 1,  /* power-on, or a native process start */
    PORT_RESET_PIN = 2,       /* reset pin (button, debugger) */
    PORT_RESET_SOFTWARE = 3,  /* a software reset request */
    PORT_RESET_WATCHDOG = 4,  /* the independent watchdog expired (interrupts off or the core locked up) */
    PORT_RESET_STALL = 5,     /* the main loop stalled with interrupts on: the port reset it */
    PORT_RESET_FAULT = 6,     /* a fault or an unexpected exception: the port reset */
    PORT_RESET_BROWNOUT = 7,  /* supply below the brown-out level */
    PORT_RESET_LOW_POWER = 8, /* low-power management reset */
};

/* Cause of the last reset (enum port_reset_cause). */
uint8_t port_reset_cause(void);

/* Start-up reports for the host, sent by the app as TEXT events after boot and after every handshake:
 * index 0 is the reset report (e.g. "fault pc=0800123c lr=08000f01 cfsr=00010000 hfsr=40000000 #2",
 * where #2 counts the boots since power-on), further ones what the port found at start-up (a crystal that
 * did not start). Fills severity (MAVLink MAV_SEVERITY), code (TEXT.code, the schema's enum event) and a
 * NUL-terminated text of at most cap - 1 characters; returns false when index is past the last report. */
bool port_boot_report(unsigned index, uint8_t *severity, uint16_t *code, char *text, size_t cap);

/* Which board this is (enum port_board). */
uint8_t port_board(void);

/* End the program with a status code (process exit; semihosting exit on the MCU, where supported). */
void port_exit(int code);

#endif /* MFLC_PORT_H */
