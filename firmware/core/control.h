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
 * D1 - swing-up by substitute targets (seed chapter 2.2.1). Three sections:
 *   SWING      the knowledge Q(s, dx) picks dx; x_T = x_now + dx (eq. 2.1); a PD drives the cart to x_T.
 *   INVERTED   entered when |wrap(theta)| < capture_angle: pole PD (theta -> 0, rate omega) plus a
 *              cart-position outer PD (x -> x_T of the last decision), outputs summed.
 *   INIT       initialisation: PD back to x_home with a swing-attenuating term -init_damp * omega; entered
 *              when the pole falls out of the inverted section (|theta| > release_angle), after
 *              inverted_hold_ticks in the inverted section (seed: "initialise after 3 s"), after
 *              max_renewals decisions without capture (seed: "after 10 times knowledge renewal"), or on
 *              d1_request_init() (constraint encounter, decided by the app). Leaves to SWING when
 *              |x - x_home| <= home_tol, |v| <= home_v_tol and |omega| <= home_omega_tol.
 * Decision rule (substitute target renewal, SWING only), config renew:
 *   D1_RENEW_ON_REACH      |x - x_T| <= reach_tol, or max_ticks since the last decision;
 *   D1_RENEW_OMEGA_ZERO    omega changed sign (or reached 0) since the last tick, or max_ticks;
 *   D1_RENEW_EVERY         every max_ticks ticks.
 * The first SWING tick always requests a decision. When d1_step() returns D1_FLAG_DECISION the app
 * recognises the state, selects dx and calls d1_set_dx() before the next tick: x_T = x (at this tick) + dx.
 * The output of the requesting tick still used the previous target (one-sample latency, documented).
 * Sign conventions are carried by the (signed) gains in the configuration.
 * ====================================================================================================== */

/* D1 sections (the low bits of d1_step()'s return value). */
enum d1_section {
    D1_SWING = 0,
    D1_INVERTED = 1,
    D1_INIT = 2,
};

/* Flags or'ed into d1_step()'s return value. */
#define D1_SECTION_MASK 0x0F
#define D1_FLAG_DECISION 0x10        /* select a new dx now and call d1_set_dx() */
#define D1_FLAG_SECTION_CHANGED 0x20 /* this tick ran a different section from the previous one */

/* Decision rules. */
enum d1_renew {
    D1_RENEW_ON_REACH = 0,
    D1_RENEW_OMEGA_ZERO = 1,
    D1_RENEW_EVERY = 2,
};

/* Sensor frame of the cart-pendulum (Q16.16 SI). */
typedef struct {
    q16_t x;      /* cart position [m] */
    q16_t v;      /* cart velocity [m/s] */
    q16_t theta;  /* pole angle [rad], 0 = upright, pi = hanging */
    q16_t omega;  /* pole angular velocity [rad/s] */
} d1_sensors_t;

/* D1 configuration. */
typedef struct {
    pd_config_t swing_pd;        /* cart position to x_T: setpoint x_T, measurement x, rate v */
    pd_config_t pole_pd;         /* inverted: setpoint 0, measurement wrap(theta), rate omega */
    pd_config_t cart_pd;         /* inverted outer loop: setpoint x_T, measurement x, rate v */
    pd_config_t init_pd;         /* initialisation: setpoint x_home, measurement x, rate v */
    q16_t init_damp;             /* swing attenuation during INIT: u += -init_damp * omega [V/(rad/s)] */
    q16_t capture_angle;         /* SWING -> INVERTED when |theta| < capture_angle [rad] */
    q16_t release_angle;         /* INVERTED -> INIT when |theta| > release_angle [rad] */
    uint32_t inverted_hold_ticks; /* INVERTED -> INIT after this many ticks (0: never) */
    uint32_t max_renewals;       /* SWING -> INIT after this many decisions (0: never) */
    q16_t x_home;                /* initial position [m] */
    q16_t home_tol;              /* INIT -> SWING tolerances */
    q16_t home_v_tol;
    q16_t home_omega_tol;
    uint8_t renew;               /* enum d1_renew */
    q16_t reach_tol;             /* D1_RENEW_ON_REACH tolerance [m] */
    uint32_t max_ticks;          /* decision timeout / period in ticks (>= 1) */
    q16_t v_min;                 /* output saturation [V] */
    q16_t v_max;
} d1_config_t;

/* D1 controller state. */
typedef struct {
    d1_config_t cfg;
    pd_t swing, pole, cart, init;
    uint8_t section;
    bool started;            /* a tick has run since init/reset */
    bool need_decision;      /* first SWING tick after entry */
    q16_t x_target;          /* x_T [m] */
    q16_t x_at_decision;     /* x_now of the tick that requested the decision */
    q16_t prev_omega;
    uint32_t ticks_since_decision;
    uint32_t ticks_in_section;
    uint32_t renewals;       /* decisions since the current SWING section began */
    bool init_requested;
} d1_ctrl_t;

/* Initialise (starts in SWING, x_T = x_home); MFLC_ERR_ARG on an invalid configuration. */
MFLC_WARN_UNUSED int d1_init(d1_ctrl_t *c, const d1_config_t *cfg);

/* Back to the start of an episode (SWING, PD states cleared). */
void d1_reset(d1_ctrl_t *c);

/* One 100 Hz tick: runs the section, writes the saturated voltage, returns section | flags (>= 0) or
 * MFLC_ERR_ARG. Scaling and overflow: Q16.16 throughout, PD sums in int64, output saturated to
 * [v_min, v_max]. */
MFLC_WARN_UNUSED int d1_step(d1_ctrl_t *c, const d1_sensors_t *s, q16_t *volts_out);

/* Apply the selected substitute target displacement: x_T = x_now + dx (eq. 2.1), saturating. */
void d1_set_dx(d1_ctrl_t *c, q16_t dx);

/* Force the initialisation section from the next tick (e.g. a constraint encounter). */
void d1_request_init(d1_ctrl_t *c);

/* ======================================================================================================
 * D2 lean control (seed 3.2, fig. 3.7): a PD on the lean angle with theta_T as the reference moves the cart
 * so that the pole tracks theta_T. One operation is the action of Table 3.2 applied twice:
 *   ACCEL  theta_T = theta_T1 until the accumulated sum of |V| per sample reaches V_out1,
 *   DECEL  theta_T = theta_T2 until the sum of |V| accumulated since DECEL began reaches V_out2,
 *   HOLD   theta_T = 0 (stabilise where it is).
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

/* D2 lean configuration. */
typedef struct {
    pd_config_t lean_pd;   /* setpoint theta_T, measurement wrap(theta), rate omega -> V */
} d2_lean_config_t;

/* D2 lean state. */
typedef struct {
    pd_t pd;
    uint8_t phase;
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
} d2_drone_config_t;

/* Drone state. */
typedef struct {
    d2_drone_config_t cfg;
    pd_t px, py;
    q16_t goal_x, goal_y;
    d2_attitude_t learned;     /* angles chosen by the knowledges */
    uint32_t ticks;            /* since the last decision */
    bool started;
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
 * roll, pitch, yaw), mapped to angles on angle_axis (theta_T = -0.25 + 0.05 i) and applied with
 * d2_drone_set_targets(). actions_out (3 entries) may be NULL. */
MFLC_WARN_UNUSED int d2_drone_decide(d2_drone_t *c, policy_t *p, const int16_t *const rows[3], uint32_t n_actions,
                                     const disc_axis_t *angle_axis, uint32_t *actions_out);

/* ======================================================================================================
 * D3 compound function (seed 4.4): Q_All(a) = min_n Q_n(s_n, a) (eq. 4.7), K(a) = the n attaining it
 * (eq. 4.8, ties: lowest n), CQ = {Q_All, K} (eq. 4.9); the executed action is argmax_a Q_All(a) (ties:
 * lowest a) and only the source agent K(action) is updated (by the host).
 * ====================================================================================================== */

/* Maximum number of merged agents and actions. */
#define D3_MAX_AGENTS 8u

/* Merge n_agents rows of n_actions entries (same Q format); q_all_out/k_out (n_actions each) may be NULL.
 * Errors: MFLC_ERR_ARG (NULL rows, 0 or too many agents/actions). */
MFLC_WARN_UNUSED int d3_merge(const int16_t *const *rows, uint32_t n_agents, uint32_t n_actions,
                              uint32_t *action_out, uint32_t *source_out, int16_t *q_all_out, uint8_t *k_out);

#endif /* MFLC_CONTROL_H */
