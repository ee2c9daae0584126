/* design_d3.c - D3 (chapter 4): compound function of goal attainment and obstacle avoidance, mobile robot.
 *
 * Table 0 is the goal agent Q1(dG, A), dG on d3_g_* (Table 4.2: -10..10 m step 2 -> 11 states); table 1 the
 * obstacle agent Q2(dO, A), dO on d3_o_* (-2..2 m step 0.5 -> 9). Both share the action space A =
 * rotation (d3_rot_*: -1..1 rad step 0.5, 5) x travel (d3_tr_*: 0.1..0.5 m step 0.2, 3), row-major with
 * the rotation major: k = i_rot * n_travel + i_travel (15 actions). Values are Q3.12 in [0, 1].
 * Recognition from HIL_ROBOT (the host trainer mirrors it):
 *     dG = +goal_dist if goal_bearing >= 0 (goal on the left, counter-clockwise side), else -goal_dist;
 *     dO = +obst_dist if obst_bearing >= 0, else -obst_dist     (clearances beyond 2 m fall in the edge bins).
 * With d3_state_dims = 2 the states are the seed's {dX, dY} instead: the goal (obstacle) offset in the robot
 * frame, forward = dist * cos(bearing), left = dist * sin(bearing), each on the same axis, s = i_fwd * n + i_left.
 * The obstacle's dist is its clearance plus d3_o_offset (0 by default; one grid step keeps the obstacle's direction
 * at contact, where the clearance vector would otherwise fall into the centre cell).
 * The second-nearest obstacle of the frame (obst2_dist, obst2_bearing), when within the obstacle axis, is a second
 * state of the same obstacle agent: its row enters the merge beside the agent's row at the nearest obstacle, so
 * Q_All is the min over both (an action is as bad as it is near either) and the agent objects to an action that
 * leaves one obstacle for the other; K is the obstacle agent whichever of its rows gave the min. Only the compound
 * function (d3_agents 3) does this; in the training phases each agent decides on its own state alone. Learning is
 * unchanged: the agent's state is the nearest obstacle's, and only that entry is updated.
 * A decision is taken on the first running tick after EPISODE start and on every tick whose HIL_ROBOT
 * flags bit0 (previous command done) is set: d3_merge (eq. 4.7-4.9) builds Q_All = min(Q1, Q2) and
 * K per action over the agents d3_agents names (bit n: table n; one agent alone in the training phases);
 * the configured policy is applied to the Q_All row (greedy = d3_merge's argmax, ties to the
 * lowest action) and the executed action's source K is reported. ACT_ROBOT carries the command every tick,
 * flags bit3 on the deciding tick; failsafe: zero command, bit0. EXPERIENCE: one record per decision for
 * the previous one with table_id = K (only the source agent is updated, eq. 4.9).
 */
#include <string.h>

#include "app_internal.h"

#define P(id) app_param(a, MFLC_PARAM_##id)

static int d3_configure(app_t *a)
{
    app_d3_t *d = &a->u.d3;
    int rc;
    d->axes[0] = (disc_axis_t){P(D3_G_MIN), P(D3_G_MAX), P(D3_G_STEP)};
    d->axes[1] = (disc_axis_t){P(D3_O_MIN), P(D3_O_MAX), P(D3_O_STEP)};
    d->axes[2] = (disc_axis_t){P(D3_ROT_MIN), P(D3_ROT_MAX), P(D3_ROT_STEP)};
    d->axes[3] = (disc_axis_t){P(D3_TR_MIN), P(D3_TR_MAX), P(D3_TR_STEP)};
    uint32_t nrot, ntr;
    if ((rc = disc_axis_bins(&d->axes[2], &nrot)) < 0 || (rc = disc_axis_bins(&d->axes[3], &ntr)) < 0 ||
        (rc = disc_axis_bins(&d->axes[1], &d->n_obst)) < 0) {
        return rc;
    }
    if (nrot * ntr > QTABLE_MAX_ACTIONS) {
        return MFLC_ERR_ARG;
    }
    d->n_travel = ntr;
    size_t dims = (size_t)P(D3_STATE_DIMS);
    for (unsigned t = 0; t < 2u; t++) {
        disc_axis_t sa[2] = {d->axes[t], d->axes[t]}; /* dims 2: (forward, left) on the same grid */
        uint32_t ns, h;
        if ((rc = disc_state_count(sa, dims, &ns)) < 0 || (rc = disc_hash(sa, dims, &d->axes[2], 2, &h)) < 0 ||
            (rc = app_table_init(a, t, QTABLE_KIND_DENSE, ns, nrot * ntr, h)) < 0) {
            return rc;
        }
    }
    return MFLC_OK;
}

static void d3_reset(app_t *a)
{
    app_d3_t *d = &a->u.d3;
    d->pending = true;
    d->stopped = false;
    d->have_prev = false;
    d->collided = false;
    d->rot = d->travel = 0;
}

/* Agent states of a HIL_ROBOT frame (d3_state_dims: README): st[0] the goal agent's, st[1] the obstacle agent's
 * (nearest obstacle), st[2] the obstacle agent's at the second-nearest obstacle, or D3_NO_STATE when that one is
 * beyond the obstacle axis (its clearance plus d3_o_offset above d3_o_max). */
#define D3_NO_STATE 0xFFFFFFFFu
static void d3_states(const app_t *a, const mflc_hil_robot_t *in, uint32_t st[3])
{
    const app_d3_t *d = &a->u.d3;
    /* d3_o_offset: the obstacle's clearance plus one grid step keeps its direction at contact (README) */
    const int16_t raw_d[3] = {in->goal_dist, in->obst_dist, in->obst2_dist};
    const int16_t raw_b[3] = {in->goal_bearing, in->obst_bearing, in->obst2_bearing};
    bool two = P(D3_STATE_DIMS) == 2;
    for (unsigned t = 0; t < 3u; t++) {
        const disc_axis_t *ax = &d->axes[t ? 1 : 0];
        q16_t dist = app_from_raw(raw_d[t], 1000), bear = app_from_raw(raw_b[t], 10000);
        if (t) {
            dist = q16_add(dist, P(D3_O_OFFSET));
        }
        int rc;
        if (t == 2u && dist > ax->max) {
            rc = -1;
        } else if (two) {
            /* robot frame: forward = d cos(bearing), left = d sin(bearing) (bearing counter-clockwise) */
            disc_axis_t sa[2] = {*ax, *ax};
            q16_t v[2] = {q16_mul(dist, q16_cos(bear)), q16_mul(dist, q16_sin(bear))};
            rc = disc_state_index(sa, 2, v, &st[t]);
        } else {
            rc = disc_axis_index(ax, raw_b[t] >= 0 ? dist : q16_neg(dist), &st[t]);
        }
        if (rc < 0) {
            st[t] = t == 2u ? D3_NO_STATE : 0u;
        }
    }
}

/* Experience of the previous decision ending at this frame (next_action 0xFFFF: terminal). */
static void d3_experience(app_t *a, const mflc_hil_robot_t *in, const uint32_t st[2], uint16_t next_action,
                          uint8_t events)
{
    app_d3_t *d = &a->u.d3;
    if (!d->have_prev) {
        return;
    }
    if (d->collided || (in->flags & MFLC_HIL_ROBOT_FLAGS_COLLISION)) {
        events |= APP_EV_COLLISION;
    }
    if (app_from_raw(in->goal_dist, 1000) <= P(D3_GOAL_RADIUS)) {
        events |= APP_EV_SUCCESS;
    }
    int16_t raw[MFLC_RAW_D3_ROBOT_COUNT] = {
        [MFLC_RAW_D3_ROBOT_GOAL_DIST] = in->goal_dist,
        [MFLC_RAW_D3_ROBOT_GOAL_BEARING] = in->goal_bearing,
        [MFLC_RAW_D3_ROBOT_OBST_DIST] = in->obst_dist,
        [MFLC_RAW_D3_ROBOT_OBST_BEARING] = in->obst_bearing,
        [MFLC_RAW_D3_ROBOT_COLLISION] = (int16_t)((in->flags & MFLC_HIL_ROBOT_FLAGS_COLLISION) || d->collided ? 1 : 0),
        [MFLC_RAW_D3_ROBOT_GOAL_DIST_PREV] = d->prev_goal_mm,
        [MFLC_RAW_D3_ROBOT_OBST_DIST_PREV] = d->prev_obst_mm,
        [MFLC_RAW_D3_ROBOT_GOAL_STATE_PREV] = (int16_t)d->prev_state[0],
        [MFLC_RAW_D3_ROBOT_OBST_STATE_PREV] = (int16_t)d->prev_state[1],
        [MFLC_RAW_D3_ROBOT_GOAL_STATE] = (int16_t)st[0],
        [MFLC_RAW_D3_ROBOT_OBST_STATE] = (int16_t)st[1],
        [MFLC_RAW_D3_ROBOT_OBST2_STATE_PREV] = (int16_t)d->prev_state[2], /* D3_NO_STATE: -1 */
    };
    uint8_t k = d->prev_source;
    app_send_experience(a, k, d->prev_state[k], d->prev_action, st[k], next_action, events, raw,
                        MFLC_RAW_D3_ROBOT_COUNT);
}

static void d3_end(app_t *a, uint8_t why)
{
    app_d3_t *d = &a->u.d3;
    const mflc_hil_robot_t *in = &a->sensor.u.hil_robot;
    uint32_t st[3];
    d3_states(a, in, st);
    d3_experience(a, in, st, 0xFFFFu, (uint8_t)(APP_EV_END | why));
    d->have_prev = false;
    d->pending = false;
    d->stopped = true;
    d->rot = d->travel = 0; /* the next command comes with the next EPISODE start */
}

static void d3_tick(app_t *a, bool running)
{
    app_d3_t *d = &a->u.d3;
    const mflc_hil_robot_t *in = &a->sensor.u.hil_robot;
    uint8_t flags = 0;
    if (in->flags & MFLC_HIL_ROBOT_FLAGS_COLLISION) {
        d->collided = true;
    }
    bool safe = failsafe_active(&a->fs);
    if (running && !safe && !d->stopped && (d->pending || (in->flags & MFLC_HIL_ROBOT_FLAGS_DONE)) && a->n_tables >= 2u) {
        d->pending = false;
        uint32_t st[3];
        d3_states(a, in, st);
        uint32_t na = a->n_actions[0];
        /* the agents d3_agents merges (bit n: table n), in table order, so ties still go to the lower table */
        uint32_t mask = P(D3_AGENTS);
        const int16_t *rows[3] = {NULL, NULL, NULL};
        uint8_t ids[3] = {0, 0, 0};
        uint32_t n_agents = 0;
        bool ok = true;
        for (unsigned t = 0; t < 2u; t++) {
            if (mask & (1u << t)) {
                rows[n_agents] = qtable_row(&a->store[t], st[t]);
                ok = ok && rows[n_agents] != NULL;
                ids[n_agents++] = (uint8_t)t;
            }
        }
        if (n_agents == 2u && st[2] != D3_NO_STATE) {
            /* the compound function (not a training phase): the obstacle agent at the second obstacle too, one
             * more row of the same agent after its first, so the merge's ties still go to the goal agent */
            rows[n_agents] = qtable_row(&a->store[1], st[2]);
            ok = ok && rows[n_agents] != NULL;
            ids[n_agents++] = 1u;
        }
        /* the compound function's ties turn away from the nearest obstacle: with it on the right (the lateral
         * index of its state below the axis' centre) the merge and the policy see the rotations reversed, so a
         * row of equal values turns left, as the mirror image of the same row with the obstacle on the left
         * turns right */
        uint32_t lat = P(D3_STATE_DIMS) == 2 ? st[1] % d->n_obst : st[1];
        uint32_t flip = n_agents >= 2u && lat < d->n_obst / 2u ? d->n_travel : 0u;
        int16_t q_all[QTABLE_MAX_ACTIONS];
        uint8_t k_of[QTABLE_MAX_ACTIONS];
        uint32_t act = 0, src = 0;
        if (!ok || n_agents == 0u || d3_merge(rows, n_agents, na, flip, &act, &src, q_all, k_of) < 0) {
            act = 0;
            src = ids[0];
        } else {
            uint32_t pick = act;
            if (policy_step(&a->policy, q_all, na, &pick) == MFLC_OK && pick < na) {
                act = pick;
            }
            src = ids[k_of[act]];
            act = d3_mirror(act, na, flip);
        }
        d3_experience(a, in, st, (uint16_t)act, 0);
        q16_t rot = 0, tr = 0;
        if (disc_axis_value(&d->axes[2], act / d->n_travel, &rot) < 0 ||
            disc_axis_value(&d->axes[3], act % d->n_travel, &tr) < 0) {
            rot = tr = 0;
        }
        d->rot = rot;
        d->travel = tr;
        d->have_prev = true;
        d->prev_state[0] = st[0];
        d->prev_state[1] = st[1];
        d->prev_state[2] = n_agents == 3u ? st[2] : D3_NO_STATE; /* the row the merge used, if any */
        d->prev_action = (uint16_t)act;
        d->prev_source = (uint8_t)src;
        d->prev_goal_mm = in->goal_dist;
        d->prev_obst_mm = in->obst_dist;
        d->collided = false;
        a->decisions++;
        flags |= MFLC_ACT_ROBOT_FLAGS_NEW_COMMAND;
    }
    q16_t rot = d->rot, tr = d->travel;
    if (!running || safe) {
        rot = tr = 0;
    }
    if (safe) {
        flags |= MFLC_ACT_ROBOT_FLAGS_FAILSAFE;
    }
    a->section = safe ? MFLC_SECTION_SAFE : (running ? MFLC_SECTION_SWING : MFLC_SECTION_IDLE);

    mflc_act_robot_t *o = APP_OUT(a, MFLC_MSG_ACT_ROBOT, act_robot);
    o->tick = in->tick;
    o->rotation = app_to_raw16(rot, 10000);
    o->travel = app_to_raw16(tr, 1000);
    o->flags = flags;
    app_send_act(a);
}

const app_design_t app_design_d3 = {
    .sensor_msg = MFLC_MSG_HIL_ROBOT,
    .configure = d3_configure,
    .reset = d3_reset,
    .end = d3_end,
    .tick = d3_tick,
};
