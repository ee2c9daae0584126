/* app.h - the firmware application: link dispatch, handshake, tables, parameters, 100 Hz / lockstep ticks.
 *
 * The app is an instance struct (app_t) so tests can run several; the ports call app_run(), which owns one
 * static instance and never returns. Everything the app does per received byte or per tick is bounded:
 * no heap, no floating point, no blocking except port_link_write().
 *
 * Each design (D1, D2 lean, D2 drone, D3) lives in its own design_*.c behind the hooks of app_internal.h;
 * its tables, raw experience fields and parameters are documented in firmware/app/README.md.
 */
#ifndef MFLC_APP_H
#define MFLC_APP_H

#include <stdbool.h>
#include <stdint.h>

#include "control.h"
#include "discretise.h"
#include "failsafe.h"
#include "can.h"
#include "frame.h"
#include "mflc_msgs.h"
#include "policy.h"
#include "qtable.h"

#define APP_MAX_TABLES 3u
/* Bytes per table slot (two slots per table): holds the D1 table (2,970 B) dense, or a sparse table of
 * 16384 / 24 = 682 records of a uint16 state and 11 actions (the drone of D2). */
#define APP_SLOT_BYTES 16384u
/* Free-running ticks send the actuator frame first; what the tick sends before it waits here (bytes). */
#define APP_LATER_BYTES 320u
/* EXPERIENCE records kept for EXP_REQUEST (the host asks again for records it missed). */
#define APP_EXP_RING 16u
/* Refusals remembered, so a repeated refused request is answered with the same refusal. */
#define APP_REFUSED_KEPT 4u
/* Largest encoded actuator frame (ACT_DRONE: 12-byte payload), kept for a repeated sensor frame. */
#define APP_ACT_FRAME_MAX 24u

/* Experience event bits (EXPERIENCE.events; bits experience_events of protocol/schema.toml). */
#define APP_EV_SUCCESS MFLC_EXPERIENCE_EVENTS_SUCCESS
#define APP_EV_CART MFLC_EXPERIENCE_EVENTS_CART
#define APP_EV_TIP MFLC_EXPERIENCE_EVENTS_TIP
#define APP_EV_RANGE MFLC_EXPERIENCE_EVENTS_RANGE
#define APP_EV_COLLISION MFLC_EXPERIENCE_EVENTS_COLLISION
#define APP_EV_END MFLC_EXPERIENCE_EVENTS_END
#define APP_EV_RENEWALS MFLC_EXPERIENCE_EVENTS_RENEWALS
#define APP_EV_OVER_SPEED MFLC_EXPERIENCE_EVENTS_OVER_SPEED

/* Text event codes (TEXT.code). */
enum app_event {
    APP_EVT_BOOT = 1,
    APP_EVT_FAILSAFE_ENTERED = 2,
    APP_EVT_FAILSAFE_RELEASED = 3,
    APP_EVT_GUARD = 4,
    APP_EVT_TABLE_SWAPPED = 5,
    APP_EVT_OVERRUN = 6,
    APP_EVT_VERSION_MISMATCH = 7,
    APP_EVT_D1_INIT_TIMEOUT = 8, /* D1: initialisation exceeded d1_init_ticks, operator reset needed */
    APP_EVT_UPDATE_LOST = 9,     /* a Q update could not be applied (sparse table full) */
};

/* A refusal sent (ACK with code != OK), kept for a repeat of the request. */
typedef struct {
    uint16_t seq;
    uint8_t msg_id;
    uint8_t code;
    uint32_t detail;
} app_refusal_t;

/* The link of protocol v2 (PROTOCOL.md: requests, replies and retries): the session, the request sequence,
 * the kept actuator frame of the last lockstep tick and the experience ring. */
typedef struct {
    uint32_t nonce;              /* HELLO nonce of the session (a repeated HELLO keeps the session) */
    uint16_t rx_seq;             /* sequence id of the last request executed */
    bool nak_valid;              /* ACK(SEQUENCE) sent for the current gap ... */
    uint16_t nak_trigger;        /* ... on the frame with this seq (a resent round gets a new one) */
    uint8_t bad_notified;        /* ERROR(0) sent since the last good frame (at most 4) */
    app_refusal_t refused[APP_REFUSED_KEPT];
    uint8_t refused_next;
    bool tick_valid;             /* a lockstep tick ran in this session ... */
    uint16_t last_tick;          /* ... for this sensor tick ... */
    uint16_t last_tick_seq;      /* ... after the request with this seq */
    uint8_t act_frame[APP_ACT_FRAME_MAX]; /* its actuator frame as sent, for a repeated sensor frame */
    uint8_t act_len;
    uint16_t begin_seq[APP_MAX_TABLES]; /* seq of the TABLE_BEGIN of each table's transfer (its chunks carry it) */
    uint16_t exp_seq;            /* sequence id of the next EXPERIENCE record */
    uint8_t exp_kept;            /* records in the ring (<= APP_EXP_RING) */
    mflc_experience_t exp_ring[APP_EXP_RING];
    /* counters (what a noisy line did) */
    uint32_t duplicates;         /* repeated requests answered without being executed again */
    uint32_t gaps;               /* requests and sensor frames refused because one before them was lost */
    uint32_t repeated_ticks;     /* sensor frames of the tick just run, answered from the kept frame */
    uint32_t stale;              /* sensor frames older than the last tick, ignored */
} app_link_t;

typedef struct app_design app_design_t;

/* D1 (chapter 2) state of the application: the trial state machine of control.h (firmware/app/design_d1.c). */
typedef struct {
    d1_ctrl_t ctrl;
} app_d1_t;

/* D2 lean (seed 3.2) state: one operation = one selection in each knowledge, then the V_out-budgeted PD. */
typedef struct {
    disc_axis_t axes[2];         /* theta_T (state axis), V_out (action axis) */
    d2_lean_t ctrl;
    bool pending;                /* select the operation on the next running tick */
    bool have_op;                /* an operation was selected; its experience is due at EPISODE end */
    uint32_t sel[2];             /* flat selections k = i_theta * n_vout + i_vout in tables 0 and 1 */
    int16_t x_start;             /* x at the selection [1e-4 m] */
    int16_t target_mm;           /* x_T of the EPISODE start [1e-3 m] (later EPISODE commands carry their own) */
    uint16_t phase_ticks[2];     /* ticks run in ACCEL, DECEL */
    uint16_t op_ticks;           /* ticks since the selection */
    bool guard_hit;              /* the constraint guard tripped during the operation */
} app_d2l_t;

/* D2 drone (seed 3.3) state: three sparse knowledges over (x, y, vx, vy), decisions every renew ticks. */
typedef struct {
    disc_axis_t axes[5];         /* x, y, vx, vy (state, vx/vy share d2d_v_*), theta_T (action) */
    d2_drone_config_t cfg;
    d2_drone_t ctrl;
    bool have_prev;              /* a decision awaits its experience records */
    uint32_t prev_state;
    uint16_t prev_act[3];        /* roll, pitch, yaw action indices */
    int16_t prev_dist_mm;        /* goal distance at the previous decision [1e-3 m] */
    int16_t goal_mm[2];          /* goal x, y of the EPISODE start [1e-3 m] */
    uint8_t mode;                /* D2_DRONE_LEARNED / D2_DRONE_PD of the last tick */
} app_d2d_t;

/* D3 (chapter 4) state: two dense agents merged by d3_merge, one command per decision. */
typedef struct {
    disc_axis_t axes[4];         /* dG, dO (state axes of tables 0, 1), rotation, travel (action axes) */
    uint32_t n_travel;           /* travel grid points (action k = i_rot * n_travel + i_travel) */
    uint32_t n_obst;             /* obstacle axis points (the lateral index of the obstacle's state) */
    bool pending;                /* decide on the next running tick whatever the done flag */
    bool stopped;                /* EPISODE end: no new command until the next start */
    bool have_prev;
    uint32_t prev_state[3];      /* goal, obstacle and second-obstacle state at the previous decision */
    uint16_t prev_action;
    uint8_t prev_source;         /* K of the executed action */
    int16_t prev_goal_mm, prev_obst_mm;
    bool collided;               /* HIL_ROBOT collision bit seen since the previous decision */
    q16_t rot, travel;           /* command in progress */
} app_d3_t;

/* The CAN end of the link (PORT_LINK_CAN): the reassembler and the transfer being sent. */
typedef struct {
    bool on;                     /* the link is CAN frames, not a byte stream */
    uint8_t node;                /* this firmware's node (1..7) */
    uint8_t tid;                 /* transfer id of the last transfer sent (0..31, wrapping) */
    uint8_t act_id;              /* message id of the kept actuator payload (link.act_frame) */
    mflc_can_rx_t rx;
    mflc_can_tx_t tx;
} app_can_t;

/* Incomplete CAN reassemblies older than this are dropped (the host sends a message's frames back to back). */
#define APP_CAN_REASSEMBLY_MS 1000u

/* One firmware instance. */
typedef struct {
    mflc_deframer_t rx;
    app_can_t can;
    mflc_msg_t in;               /* message being handled */
    mflc_msg_t out;              /* message being sent */
    uint8_t tx[MFLC_FRAME_MAX_ENCODED];
    bool deferring;              /* in a free-running tick before its actuator frame: frames wait in `later` */
    uint16_t later_len;
    uint8_t later[APP_LATER_BYTES];
    int32_t params[MFLC_PARAM_COUNT];
    bool paired;                 /* a HELLO with our version and schema was received */
    app_link_t link;
    uint8_t mode;                /* enum mflc_mode requested by the host */
    uint32_t tick;               /* ticks run */
    uint32_t episode;
    uint32_t decisions;
    uint32_t failsafes;
    bool have_sensors;           /* a HIL frame was received (free-run uses the latest) */
    mflc_msg_t sensor;           /* latest HIL sensor frame (its id selects the member) */
    bool configured;             /* stores and controllers built from the parameters */
    bool keep_tables;            /* configure() keeps the running controllers' state (a gain changed) */
    bool checking;               /* configure()'s first pass: tables are checked, not built */
    uint8_t n_tables_before;     /* tables built before this configure() (kept when their shape is unchanged) */
    bool guard_release;          /* EPISODE start: release a latched constraint guard at the next tick */
    const app_design_t *design;
    uint8_t section;             /* control section of the last tick (telemetry) */
    int16_t episode_target[2];   /* EPISODE.target [1e-3 m] */

    /* tables */
    qtable_store_t store[APP_MAX_TABLES];
    uint8_t n_tables;
    uint8_t table_error[APP_MAX_TABLES];

    uint32_t n_states[APP_MAX_TABLES], n_actions[APP_MAX_TABLES];
    uint32_t disc_hash[APP_MAX_TABLES];
    policy_t policy;
    failsafe_t fs;

    /* the running design's own state */
    union {
        app_d1_t d1;
        app_d2l_t d2l;
        app_d2d_t d2d;
        app_d3_t d3;
    } u;
} app_t;

/* Initialise an instance with the schema's default parameters (IDLE, unpaired). */
void app_init(app_t *a);

/* Feed received link bytes: frames are decoded and handled, replies written through port_link_write(). */
void app_feed(app_t *a, const uint8_t *bytes, size_t len);

/* Switch the instance's link to CAN frames for node (1..7): every message is then sent as CAN frames through
 * port_can_send(), and received ones are given to app_feed_can(). */
void app_use_can(app_t *a, uint8_t node);

/* Feed one received CAN frame: a completed message is handled; a bad frame is dropped and counted. */
void app_feed_can(app_t *a, const mflc_can_frame_t *f);

/* Called from the main loop when the port's 100 Hz timer fired (free-running mode ticks here). */
void app_timer_tick(app_t *a);

/* The firmware's main loop; never returns. */
void app_run(void);

#endif /* MFLC_APP_H */
