/* slcan.h - the serial-line CAN protocol (SLCAN, "Lawicel") that USB-CAN adaptors speak, as the CAN end of a byte
 * link: the native firmware on a pty and the STM32 image on its USART look to python-can's `slcan` interface
 * like an adaptor with the firmware as the only other node on the bus. No heap, no floating point.
 *
 * Lines end in '\r' ('\n' is ignored). Frames: `tIIILDD..` (11-bit id, DLC 0-8, DLC data bytes in hex),
 * `TIIIIIIIILDD..` (29-bit), `rIIIL` / `RIIIIIIIIL` (remote). Commands answered with '\r' (done) or '\a'
 * (refused): `O` / `L` (open / listen only), `C` (close), `S0`-`S8` (bit rate, kept and reported), `sXXYY`
 * (bit timing register: accepted), `M`/`m` (acceptance code and mask: accepted), `Z`, `X`, `Q` (timestamps,
 * auto poll, auto start: accepted), an empty line (python-can sends one for "no data bit rate": ignored),
 * `V` -> `V1013`, `v` -> `v0100`, `N` -> `NMFLC`, `F` -> `F00` (or bit 3 set: a frame was dropped). CAN FD
 * frames (`d`, `D`, `b`, `B`) are refused: the firmware's CAN link is classic CAN. A received frame is not
 * acknowledged (no `z\r`), so the host reads only the firmware's own frames.
 * Malformed lines (bad hex, a length that is not the DLC's, a DLC above 8, an id above 0x7FF, an over-long
 * line) are refused with '\a' and counted.
 */
#ifndef MFLC_SLCAN_H
#define MFLC_SLCAN_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "can.h"

/* Longest valid line without its '\r': T + 8 id digits + DLC + 16 data digits. */
#define MFLC_SLCAN_LINE_MAX 26u
/* Longest line the firmware writes for a frame, with its '\r'. */
#define MFLC_SLCAN_FRAME_MAX 22u

enum mflc_slcan_event {
    MFLC_SLCAN_NONE = 0,    /* more bytes needed */
    MFLC_SLCAN_FRAME = 1,   /* *f holds a received frame */
    MFLC_SLCAN_COMMAND = 2, /* a command was handled: write s->reply */
    MFLC_SLCAN_ERROR = 3,   /* a malformed or refused line: write s->reply ("\a") */
};

typedef struct {
    char line[MFLC_SLCAN_LINE_MAX];
    uint8_t len;
    bool overflow;
    bool open;            /* O or L seen after the last C (reported; frames are accepted either way) */
    bool listen_only;
    int8_t bitrate_code;  /* last S<n>, -1 if none */
    char reply[8];
    uint8_t reply_len;
    uint32_t lines;       /* lines handled */
    uint32_t malformed;   /* lines refused */
    uint32_t fd_refused;  /* CAN FD frames refused */
} mflc_slcan_t;

void mflc_slcan_init(mflc_slcan_t *s);

/* Feeds one byte. Returns an enum mflc_slcan_event; *f is filled for MFLC_SLCAN_FRAME. */
int mflc_slcan_push(mflc_slcan_t *s, uint8_t byte, mflc_can_frame_t *f);

/* Writes the SLCAN line of f (with its '\r') into out[0..cap); returns its length, or 0 if cap is too small or f
 * cannot be written (DLC above 8). */
size_t mflc_slcan_format(const mflc_can_frame_t *f, char *out, size_t cap);

/* The bit rate of an S<n> code in bit/s (0 for an unknown code). */
uint32_t mflc_slcan_bitrate(int code);

#endif /* MFLC_SLCAN_H */
