/* control.h - control functions of the three designs: D1 substitute targets, D2 lean / drone, D3 merge. */
#ifndef MFLC_CONTROL_H
#define MFLC_CONTROL_H

#include <stdbool.h>
#include <stdint.h>

#include "discretise.h"
#include "fixp.h"
#include "mflc_err.h"
#include "pd.h"
#include "policy.h"

/* ======================================================================================================
 * D1 - swing-up by substitute targets (seed chapter 2.2.1): the fixed-point twin of the float reference
 * host/mflc/learning/d1.py (D1Runner.run_trial / _hold / initialise and the functions they call), see
 * docs/D1_DESIGN.md. Every function below names its float counterpart; units are Q16.16 SI.
 *
 * Trial state machine (d1_step, one call per 100 Hz tick; the checks use this tick's sensors, then the
 * section that is current after them produces this tick's output, exactly as the reference's loop body
 * "check the observation after the step, then compute the next command"):
 *   trial start   (first tick after d1_start / d1_reset, or the tick the initialisation completes):
 *                 s = cluster(x, omega), a = select(s), x_T = x + dx[a], renewals = 1, interval cleared
 *                 (swing_max = swing_angle(theta), no over-speed); output swing_pd. dx[a] = dx_min +
 *                 round(a (dx_max - dx_min) / (n - 1)) (the grid interpolated between the Q16.16 end points).
 *   SWING         each later tick, in this order: swing_max update; constraint (cart, tip) or out of the
 *                 learning range -> trial ends; capture region -> HOLD (the stabiliser runs this tick);
 *                 over-speed flag; trial ticks >= trial_ticks -> trial ends (time); renewal due (bottom
 *                 crossing with >= renew_min_ticks since the last
 *                 decision, or >= renew_max_ticks) -> s' = cluster; if renewal_limit != 0 and renewals >=
 *                 renewal_limit the trial ends (renewals) else a renewal record closes (s, a) with s' and
 *                 next_action D1_PENDING_ACTION, and the decision in s' is PENDING: it is taken at the start
 *                 of the next tick, a' = select(s'), x_T = x_renewal + dx[a'] (x at the renewal), before that
 *                 tick's checks; this tick still outputs swing_pd to the old x_T. The one-tick deferral lets
 *                 the learner's update of (s, a), sent when the record arrives, reach the table (applied at
 *                 the tick boundary) before a' is chosen from it, as the reference updates before it selects.
 *                 Output swing_pd.
 *   HOLD          (the reference's _hold) hold_ticks stabiliser outputs about the last x_T; each later tick
 *                 checks constraint_hit (cart, tip; not the learning range) -> ends (constraint), |theta| >
 *                 fall_angle -> ends (fell), hold_ticks outputs done -> ends (success).
 *   trial end     a terminal record; continuous mode -> INIT on the same tick; episodes mode -> WAIT.
 *   INIT          (the reference's initialise) upright = |theta| < fall_angle at entry; x_ref = x. While
 *                 upright: release when |x_ref - release_x| <= step and |x - release_x| < done_x, x_ref moves
 *                 toward release_x by at most step = transport_speed * 0.01 s (kept in Q32.32), output
 *                 stabiliser(x_ref); a later tick with |theta| > fall_angle also ends "upright". Not
 *                 upright: init_done -> a new trial starts on this tick; else output init_control. After
 *                 init_ticks outputs without completion -> WAIT with D1_TICK_INIT_TIMEOUT (operator reset).
 *   WAIT          output 0 V until d1_start() (EPISODE start).
 * Angles: theta in (-pi, pi] as the HIL frame carries it; a value outside [-pi, pi] is wrapped (so a
 * sensor's -pi stays -pi, as in the reference). Over-speed uses capture_omega as its speed threshold.
 * ====================================================================================================== */

/* D1 sections (also ACT_CART.section). */
enum d1_section {
    D1_WAIT = 0,     /* no trial: 0 V, waiting for d1_start (episodes mode, operator reset) */
    D1_SWING = 1,
    D1_INVERTED = 2, /* the hold of the reference (stabiliser) */
    D1_INIT = 3,
};

/* Modes (parameter d1_mode). */
enum d1_mode {
    D1_MODE_CONTINUOUS = 0, /* subjects 2, 3: trial -> INIT -> trial ... */
    D1_MODE_EPISODES = 1,   /* subject 1: trial -> WAIT until d1_start (the host resets the plant) */
};

/* Trial end reasons (experience raw[7]; 0 = a renewal record). */
enum d1_reason {
    D1_REASON_RENEWAL = 0,
    D1_REASON_INVERTED = 1,   /* captured and held hold_ticks: success */
    D1_REASON_CONSTRAINT = 2, /* cart interval or tip box (swing or hold) */
    D1_REASON_RANGE = 3,      /* out of the learning range (swing) */
    D1_REASON_RENEWALS = 4,   /* renewal limit reached (bootstraps from next_state) */
    D1_REASON_TIME = 5,       /* trial_ticks elapsed (or ended by the host) */
    D1_REASON_FELL = 6,       /* |theta| > fall_angle during the hold */
};

/* Record event bits (the EXPERIENCE.events contract, firmware/app/README.md). */
#define D1_EV_SUCCESS 0x01u
#define D1_EV_CART 0x02u
#define D1_EV_TIP 0x04u
#define D1_EV_RANGE 0x08u
#define D1_EV_END 0x20u
#define D1_EV_RENEWALS 0x40u
#define D1_EV_OVER_SPEED 0x80u

/* d1_tick_t.flags */
#define D1_TICK_DECISION 0x01u     /* an action was selected this tick */
#define D1_TICK_TRIAL_END 0x02u    /* a trial ended this tick */
#define D1_TICK_TRIAL_START 0x04u  /* a trial started this tick */
#define D1_TICK_INIT_TIMEOUT 0x08u /* the initialisation exceeded init_ticks: operator reset needed */
#define D1_TICK_WAITING 0x10u      /* section WAIT after this tick (d1_start needed) */

#define D1_MAX_BOXES 2u
#define D1_NO_ACTION 0xFFFFu
#define D1_PENDING_ACTION 0xFFFEu /* next_action of a renewal record: a' is chosen on the next tick */

/* Sensor frame of the cart-pendulum (Q16.16 SI). */
typedef struct {
    q16_t x;      /* cart position [m] */
    q16_t v;      /* cart velocity [m/s] */
    q16_t theta;  /* pole angle [rad], 0 = upright, pi = hanging, (-pi, pi] */
    q16_t omega;  /* pole angular velocity [rad/s] */
} d1_sensors_t;

/* A pendulum-tip area (open rectangle, world frame, height up from the pivot line) [m]. */
typedef struct {
    q16_t x0, x1, y0, y1;
} d1_box_t;

/* D1 configuration: every number of the experiment's [control], [thresholds], [decision], [constraints],
 * [schedule] the firmware needs (docs/D1_DESIGN.md; parameter names in protocol/schema.toml). */
typedef struct {
    disc_axis_t x_axis, w_axis, dx_axis; /* recognition (Table 2.4) and the action axis */
    q16_t v_limit;                       /* |V| saturation [V] */
    q16_t swing_kp, swing_kd;            /* swing_pd [V/m], [V s/m] */
    q16_t stab_k_theta, stab_k_omega, stab_k_x, stab_k_xdot; /* stabiliser [V/rad], [V s/rad], [V/m], [V s/m] */
    q16_t init_kp, init_kd, init_att_w, init_att;            /* init_control [V/m], [V s/m], [V s/rad], [V] */
    q16_t capture_angle, capture_omega, over_speed_angle, fall_angle; /* [rad], [rad/s], [rad], [rad] */
    q16_t transport_speed, release_x, x0; /* [m/s], [m], [m] (x0: initialisation target) */
    q16_t park_swing;                     /* init_control parks at release_x while the swing amplitude > this [rad] */
    q16_t w0;                             /* hanging pendulum's small-swing frequency (swing amplitude) [rad/s], > 0 */
    q16_t done_x, done_xdot, done_swing, done_omega; /* init_done thresholds [m], [m/s], [rad], [rad/s] */
    uint32_t renew_min_ticks, renew_max_ticks;       /* renewal interval [ticks], max >= 1 */
    uint32_t hold_ticks;                             /* success hold [ticks] */
    uint32_t trial_ticks;                            /* trial time limit [ticks], >= 1 */
    uint32_t renewal_limit;                          /* decisions per trial before "renewals" (0: none) */
    uint32_t init_ticks;                             /* initialisation time limit [ticks], >= 1 */
    q16_t learn_min, learn_max;                      /* learning range [m], closed */
    bool cart_on;                                    /* cart interval (open) in force */
    q16_t cart_min, cart_max;                        /* [m] */
    bool target_on;                                  /* substitute-target guard: clip x_T into [target_min, target_max] */
    q16_t target_min, target_max;                    /* [m] */
    uint8_t n_boxes;                                 /* tip areas in force (0..D1_MAX_BOXES) */
    d1_box_t box[D1_MAX_BOXES];
    q16_t pole_length;                               /* tip = (x + l sin theta, l cos theta) [m] */
    uint8_t mode;                                    /* enum d1_mode */
} d1_config_t;

/* One experience record (firmware/app/README.md, D1). */
typedef struct {
    uint32_t state, next_state;
    uint16_t action, next_action;    /* next_action D1_NO_ACTION: terminal; D1_PENDING_ACTION: renewal */
    uint8_t events;                  /* D1_EV_* */
    uint8_t reason;                  /* enum d1_reason */
    uint8_t section;                 /* section after the event */
    uint16_t renewals;               /* decisions taken in this trial */
    q16_t swing_max;                 /* max swing_angle of the interval [rad] */
    q16_t x_target;                  /* x_T of the decision (state, action) [m] */
    q16_t swing_start;               /* swing_angle at the trial's first decision [rad] */
    uint32_t trial;                  /* trial number (1 = first since d1_reset) */
} d1_record_t;

/* What one tick did. */
typedef struct {
    uint8_t section;                 /* section that produced the output (enum d1_section) */
    uint8_t flags;                   /* D1_TICK_* */
    uint8_t n_records;               /* 0..2: a renewal record and/or a terminal record, in this order */
    d1_record_t rec[2];
} d1_tick_t;

/* Action selection: returns the action index (< n_actions of the dx axis) for state s. */
typedef uint32_t (*d1_select_fn)(void *ctx, uint32_t state);

/* D1 controller state. */
typedef struct {
    d1_config_t cfg;
    uint32_t n_x, n_w, n_actions;
    uint8_t section;
    bool start_pending;      /* the next tick starts a trial */
    bool decide_pending;     /* the decision in state is taken at the start of the next tick */
    q16_t decide_x;          /* cart position at the renewal (x_T = decide_x + dx[a']) */
    uint32_t trial;          /* trials started */
    /* trial */
    uint32_t state;          /* s of the current decision */
    uint16_t action;
    q16_t x_target;          /* x_T [m] */
    uint32_t renewals;       /* decisions in this trial */
    uint32_t since;          /* ticks since the last decision */
    uint32_t trial_ticks;    /* ticks since the trial started */
    q16_t theta_prev;
    q16_t swing_max;         /* interval maximum of swing_angle */
    q16_t swing_start;
    bool over_speed;
    uint32_t hold;           /* stabiliser outputs in the hold */
    /* initialisation */
    uint32_t init_n;         /* outputs in the initialisation */
    bool upright;
    int64_t x_ref;           /* Q32.32 [m] */
} d1_ctrl_t;

/* Initialise: validates the configuration (MFLC_ERR_ARG: axes, ticks, mode, boxes, v_limit <= 0) and
 * calls d1_reset(). */
MFLC_WARN_UNUSED int d1_init(d1_ctrl_t *c, const d1_config_t *cfg);

/* Back to the start (trial counter 0); the next tick starts trial 1. */
void d1_reset(d1_ctrl_t *c);

/* The next tick starts a trial (EPISODE start; from any section: a running trial is dropped silently). */
void d1_start(d1_ctrl_t *c);

/* One tick. select() is called for every decision (trial start and renewals, in that order within the
 * tick). Writes the output [V] and what happened. MFLC_ERR_ARG on NULL arguments. Scaling and overflow:
 * Q16.16 signals; each control law sums its exact Q32.32 products in int64 (gains within +-2^15 V/unit,
 * differences saturated to int32, so |sum| < 2^63) and rounds and saturates once to +-v_limit. */
MFLC_WARN_UNUSED int d1_step(d1_ctrl_t *c, const d1_sensors_t *s, d1_select_fn select, void *ctx,
                             q16_t *volts_out, d1_tick_t *out);

/* Ends a running trial from outside a tick (EPISODE end / initialise), with the given extra events and
 * reason, recognising next_state from s. Fills *rec and returns 1 if a trial was running, else 0. Then:
 * to_init (continuous mode only) -> INIT from the next tick, else WAIT. */
int d1_abort(d1_ctrl_t *c, const d1_sensors_t *s, uint8_t events, uint8_t reason, bool to_init, d1_record_t *rec);

/* The parts (each the twin of the d1.py function of the same name). Voltages saturated to +-v_limit. */
q16_t d1_swing_pd(const d1_config_t *k, q16_t x_target, q16_t x, q16_t xdot);
q16_t d1_stabiliser(const d1_config_t *k, q16_t x_ref, const d1_sensors_t *s);
q16_t d1_init_control(const d1_config_t *k, const d1_sensors_t *s);
/* d1.swing_amplitude(...) <= park_swing, without acos: amplitude A = acos(c), c = cos(pi - |theta|) -
 * omega^2 / (2 w0^2) (A = pi when c <= -1), and acos is decreasing, so A <= park <=> c >= cos(park). c in
 * Q16.16: cos to <= 1 LSB, omega^2 / (2 w0^2) from exact int64 squares (|omega| clamped to 128 rad/s, where
 * c <= -1 anyway), rounded once. */
bool d1_swing_within(const d1_config_t *k, q16_t theta, q16_t omega, q16_t amplitude);
bool d1_init_done(const d1_config_t *k, const d1_sensors_t *s);
bool d1_in_capture_region(const d1_config_t *k, q16_t theta, q16_t omega);
bool d1_is_over_speed(const d1_config_t *k, q16_t theta, q16_t omega);
bool d1_bottom_crossing(q16_t theta_prev, q16_t theta);
q16_t d1_swing_angle(q16_t theta);
/* 0 none, D1_EV_CART (outside the open cart interval) or D1_EV_TIP (tip strictly inside a box). */
uint8_t d1_constraint_hit(const d1_config_t *k, q16_t x, q16_t theta);
bool d1_out_of_learning_range(const d1_config_t *k, q16_t x);
/* cluster(x, omega) = ix * n_w + iw (nearest grid point, clipped). */
uint32_t d1_cluster(const d1_ctrl_t *c, q16_t x, q16_t omega);

/* ======================================================================================================
 * D2 lean control (seed 3.2, fig. 3.7): a PD on the lean angle with theta_T as the reference moves the cart
 * so that the pole tracks theta_T. One operation is the action of Table 3.2 applied twice:
 *   ACCEL  theta_T = theta_T1 until the accumulated sum of |V| per sample reaches V_out1,
 *   DECEL  theta_T = theta_T2 until the sum of |V| accumulated since DECEL began reaches V_out2,
 *   HOLD   back to hover: hold_mode D2_HOLD_STABILISE (default) runs the inverted stabiliser
 *          V = k_th theta + k_w omega + k_x (x - x_hold) + k_v xdot: first without the position term, so the
 *          cart brakes, and from the first tick with |xdot| <= hold_v_latch with x_hold = x of that tick, so it
 *          stays where it stopped; D2_HOLD_LEAN keeps the lean PD with theta_T = 0 (the cart coasts on).
 * Budget test: after a tick's output is added, if sum >= V_out the next tick runs the next phase, so a
 * phase always runs at least one tick unless its budget is 0 (skipped at once).
 * ====================================================================================================== */

/* D2 lean phases. */
enum d2_phase {
    D2_IDLE = 0,
    D2_ACCEL = 1,
    D2_DECEL = 2,
    D2_HOLD = 3,
};

/* D2 lean HOLD phase. */
enum d2_hold_mode {
    D2_HOLD_LEAN = 0,      /* lean PD with theta_T = 0 */
    D2_HOLD_STABILISE = 1, /* full-state stabiliser on the position where HOLD began */
};

/* D2 lean configuration. */
typedef struct {
    pd_config_t lean_pd;   /* setpoint theta_T, measurement wrap(theta), rate omega -> V; out_max = v_limit */
    uint8_t hold_mode;     /* enum d2_hold_mode */
    q16_t hold_k[4];       /* stabiliser k_th [V/rad], k_w [V s/rad], k_x [V/m], k_v [V s/m] (D2_HOLD_STABILISE) */
    q16_t hold_v_latch;    /* |xdot| at or below which the hold position is taken [m/s] */
} d2_lean_config_t;

/* D2 lean state. */
typedef struct {
    pd_t pd;
    d2_lean_config_t cfg;
    uint8_t phase;
    bool hold_latched;     /* x_hold taken */
    q16_t x_hold;          /* where the cart stopped in HOLD [m] */
    q16_t theta_t[2];      /* theta_T1, theta_T2 [rad] */
    q16_t vout[2];         /* V_out1, V_out2 [V] (sum of |V| per sample) */
    int64_t v_sum;         /* sum of |V| in the current phase, Q16.16 in int64 */
} d2_lean_t;

/* Initialise (IDLE: output 0 until d2_lean_start). */
MFLC_WARN_UNUSED int d2_lean_init(d2_lean_t *c, const d2_lean_config_t *cfg);

/* Start an operation with the two (theta_T, V_out) actions; negative budgets are MFLC_ERR_RANGE. */
MFLC_WARN_UNUSED int d2_lean_start(d2_lean_t *c, q16_t theta_t1, q16_t vout1, q16_t theta_t2, q16_t vout2);

/* One tick: returns the phase that ran (enum d2_phase). Scaling and overflow: V sum in int64 (no
 * overflow in 2^31 ticks at any voltage), compared with the Q16.16 budget. */
MFLC_WARN_UNUSED int d2_lean_step(d2_lean_t *c, const d1_sensors_t *s, q16_t *volts_out);

/* Back to IDLE, PD cleared. */
void d2_lean_reset(d2_lean_t *c);

/* ======================================================================================================
 * D2 drone (seed 3.3): three knowledges Q_roll, Q_pitch, Q_yaw each choose a target angle; the choice is
 * renewed every renew_ticks (100 = 1 s at 100 Hz). Within capture_radius (1 m) of the target, position
 * PDs take over: pitch = pd_x(x_goal, x, vx), roll = pd_y(y_goal, y, vy), yaw = yaw_hold. Outputs are target
 * attitude angles [rad] for the MAVLink attitude setpoint, saturated to +-max_angle.
 * ====================================================================================================== */

/* Drone sensor frame (Q16.16 SI, horizontal plane; z is held by the vehicle). */
typedef struct {
    q16_t x, y, z;
    q16_t vx, vy, vz;
} d2_drone_sensors_t;

/* Target attitude [rad]. */
typedef struct {
    q16_t roll, pitch, yaw;
} d2_attitude_t;

/* Drone modes and flags (d2_drone_step() return value). */
#define D2_DRONE_LEARNED 0
#define D2_DRONE_PD 1
#define D2_DRONE_MODE_MASK 0x0F
#define D2_DRONE_FLAG_DECISION 0x10 /* select three new angles now and call d2_drone_set_targets() */

/* Drone configuration. */
typedef struct {
    pd_config_t pd_x;          /* x error -> pitch [rad/m] (sign by gain) */
    pd_config_t pd_y;          /* y error -> roll */
    q16_t capture_radius;      /* PD mode within this distance of the goal [m] */
    uint32_t renew_ticks;      /* decision period in ticks, >= 1 */
    q16_t max_angle;           /* |roll|, |pitch| limit [rad] */
    q16_t yaw_hold;            /* yaw target in PD mode [rad] */
    bool pd_latch;             /* once captured, PD mode until reset (no return to the learned control) */
} d2_drone_config_t;

/* Drone state. */
typedef struct {
    d2_drone_config_t cfg;
    pd_t px, py;
    q16_t goal_x, goal_y;
    d2_attitude_t learned;     /* angles chosen by the knowledges */
    uint32_t ticks;            /* since the last decision */
    bool started;
    bool captured;             /* entered the capture circle since the reset */
    uint8_t mode;
} d2_drone_t;

/* Initialise with a goal. */
MFLC_WARN_UNUSED int d2_drone_init(d2_drone_t *c, const d2_drone_config_t *cfg, q16_t goal_x, q16_t goal_y);

/* One tick: returns mode | flags. Scaling and overflow: distance test dx^2 + dy^2 < r^2 in int64 Q32.32
 * (no square root), angles saturated to +-max_angle. */
MFLC_WARN_UNUSED int d2_drone_step(d2_drone_t *c, const d2_drone_sensors_t *s, d2_attitude_t *out);

/* Apply the three selected target angles (held until the next decision), saturated to +-max_angle. */
void d2_drone_set_targets(d2_drone_t *c, q16_t roll, q16_t pitch, q16_t yaw);

/* New episode: same goal, PDs cleared, decision requested on the next tick. */
void d2_drone_reset(d2_drone_t *c);

/* The decision of seed 3.3: one action per knowledge (rows[0] = Q_roll, rows[1] = Q_pitch, rows[2] = Q_yaw,
 * each the row of the current state), selected with the policy in that order (so the PRNG draws are
 * roll, pitch, yaw), mapped to angles on angle_axis in centre-out order (disc_centre_out_bin: action 0 is
 * theta_T = 0, then -0.05, +0.05, -0.1, ...) and applied with d2_drone_set_targets(). actions_out (3 entries)
 * may be NULL. */
MFLC_WARN_UNUSED int d2_drone_decide(d2_drone_t *c, policy_t *p, const int16_t *const rows[3], uint32_t n_actions,
                                     const disc_axis_t *angle_axis, uint32_t *actions_out);

/* ======================================================================================================
 * D3 compound function (seed 4.4): Q_All(a) = min_n Q_n(s_n, a) (eq. 4.7), K(a) = the n attaining it
 * (eq. 4.8, ties: lowest n), CQ = {Q_All, K} (eq. 4.9); the executed action is argmax_a Q_All(a) (ties:
 * lowest a) and only the source agent K(action) is updated (by the host).
 * ====================================================================================================== */

/* Maximum number of merged agents and actions. */
#define D3_MAX_AGENTS 8u

/* The mirror image of action a when the actions are a grid of n_actions / n_minor major points (reversed) by
 * n_minor minor points (kept), minor fastest: d3_mirror(a) = (n_major - 1 - a / n_minor) * n_minor + a % n_minor;
 * n_minor 0: a itself. Its own inverse. */
uint32_t d3_mirror(uint32_t a, uint32_t n_actions, uint32_t n_minor);

/* Merge n_agents rows of n_actions entries (same Q format); q_all_out/k_out (n_actions each) may be NULL.
 * mirror_nt 0: entry a of the outputs (and action_out) is action a; otherwise it is action
 * d3_mirror(a, n_actions, mirror_nt), so the argmax's ties and a policy applied to q_all_out go to the mirror image
 * of the lowest action (map the chosen entry back with d3_mirror).
 * Errors: MFLC_ERR_ARG (NULL rows, 0 or too many agents/actions, n_actions not a multiple of mirror_nt). */
MFLC_WARN_UNUSED int d3_merge(const int16_t *const *rows, uint32_t n_agents, uint32_t n_actions, uint32_t mirror_nt,
                              uint32_t *action_out, uint32_t *source_out, int16_t *q_all_out, uint8_t *k_out);

#endif /* MFLC_CONTROL_H */
