/* app_internal.h - what the design modules (design_*.c) share with the application core (app.c). */
#ifndef MFLC_APP_INTERNAL_H
#define MFLC_APP_INTERNAL_H

#include <stddef.h>
#include <string.h>

#include "app.h"

/* Starts a->out as message `msg_id` and returns its `member`, cleared: only the id and that member, not the
 * whole ~530-byte union (a full clear per reply was a tenth of a lockstep tick's instructions). */
#define APP_OUT(a, msg_id, member)                                                                            \
    (memset(&(a)->out, 0, offsetof(mflc_msg_t, u) + sizeof((a)->out.u.member)), (a)->out.id = (uint8_t)(msg_id), \
     &(a)->out.u.member)

/* One design's hooks. The core calls them; each runs in bounded time. */
struct app_design {
    uint8_t sensor_msg;                 /* MFLC_MSG_HIL_* this design ticks on */
    int (*configure)(app_t *a);         /* axes, tables, controllers from the parameters; negative error */
    void (*reset)(app_t *a);            /* start of an episode (EPISODE start, MODE from IDLE) */
    void (*end)(app_t *a, uint8_t why); /* EPISODE end (why 0) or initialise (why APP_EV_TIP) */
    void (*tick)(app_t *a, bool running); /* one control tick on a->sensor; sends the actuator frame */
};

const app_design_t *design_for(uint32_t design);
extern const app_design_t app_design_d1;
extern const app_design_t app_design_d2_lean;
extern const app_design_t app_design_d2_drone;
extern const app_design_t app_design_d3;

/* Parameter value by id (raw: Q16.16 for q16 parameters). */
int32_t app_param(const app_t *a, uint16_t id);

/* Raw HIL units -> Q16.16 SI: v * 65536 / div, rounded half away from zero, saturated. */
q16_t app_from_raw(int32_t v, int32_t div);

/* Q16.16 SI -> raw int16 units: v * mul / 65536, rounded half away from zero, saturated. */
int16_t app_to_raw16(q16_t v, int32_t mul);

/* PD configuration at 100 Hz with the derivative on the measured rate, output limited to +-lim. */
pd_config_t app_pd_cfg(q16_t kp, q16_t kd, q16_t lim);

/* (Re)initialises table `id` of the design as a dense table of n_states x n_actions with hash. */
MFLC_WARN_UNUSED int app_table_init(app_t *a, unsigned id, uint8_t kind, uint32_t n_states, uint32_t n_actions,
                                    uint32_t disc_hash);

/* Sends a TEXT event (text truncated to the message's 64 bytes). */
void app_send_text(app_t *a, uint8_t severity, uint16_t code, const char *text);

/* Sends the ACT_CART answering sensor frame `tick` (volts Q16.16, sent in 0.01 V). */
void app_send_act_cart(app_t *a, uint16_t tick, q16_t volts, uint8_t section, uint8_t flags);

/* Encodes a->out and writes it to the link. */
void app_send(app_t *a);

/* Sends the actuator frame in a->out (ACT_*), stamped with the experience sequence and kept for a repeated
 * sensor frame of the same tick (PROTOCOL.md: idempotent ticks). Every design's tick ends with one. */
void app_send_act(app_t *a);

/* Sends an EXPERIENCE record; raw has n int16 values (design-specific, firmware/app/README.md). */
void app_send_experience(app_t *a, uint8_t table, uint32_t state, uint16_t action, uint32_t next_state,
                         uint16_t next_action, uint8_t events, const int16_t *raw, uint16_t n);

/* Selects an action from table `table`'s row of `state` with the configured policy (fallback: mid action). */
uint32_t app_select(app_t *a, unsigned table, uint32_t state, uint32_t n_actions);

/* Fills the common tail of an actuator frame: failsafe output, saturation and flag bits. */
q16_t app_safe_output(app_t *a, q16_t u, q16_t x, q16_t v, bool running, uint8_t *flags);

#endif /* MFLC_APP_INTERNAL_H */
