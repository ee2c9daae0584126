/* pd.c - PD / PID controller in Q16.16 (see pd.h for the scaling contract). */
#include "pd.h"

#include <stddef.h>

/* Initialise from a configuration. */
int pd_init(pd_t *pd, const pd_config_t *cfg)
{
    if (pd == NULL || cfg == NULL) return MFLC_ERR_ARG;
    if (cfg->dt <= 0 || cfg->out_min > cfg->out_max || cfg->deriv > PD_DERIV_ERROR) return MFLC_ERR_ARG;
    pd->cfg = *cfg;
    pd_reset(pd);
    return MFLC_OK;
}

/* Clear the integrator and derivative history. */
void pd_reset(pd_t *pd)
{
    pd->integral = 0;
    pd->prev = 0;
    pd->have_prev = false;
    pd->saturated = false;
}

/* One control step (PID with conditional integration). */
q16_t pd_step(pd_t *pd, q16_t setpoint, q16_t measurement, q16_t measurement_rate)
{
    const pd_config_t *c = &pd->cfg;
    /* e in int64: setpoint - measurement cannot overflow 64 bits; saturate to Q16.16 for the products */
    q16_t e = q16_sat32((int64_t)setpoint - (int64_t)measurement);

    int64_t p_term = q16_round_shift16((int64_t)c->kp * e); /* Q16.16 in int64, |.| < 2^46 */

    int64_t d_term = 0;
    switch (c->deriv) {
    case PD_DERIV_RATE:
        d_term = -q16_round_shift16((int64_t)c->kd * measurement_rate);
        break;
    case PD_DERIV_MEASUREMENT:
        if (pd->have_prev) {
            q16_t dy = q16_sat32((int64_t)measurement - (int64_t)pd->prev);
            d_term = -q16_div_round64((int64_t)c->kd * dy, c->dt); /* kd*dy is Q32.32; / dt(Q16.16) -> Q16.16 */
        }
        pd->prev = measurement;
        break;
    default: /* PD_DERIV_ERROR */
        if (pd->have_prev) {
            q16_t de = q16_sat32((int64_t)e - (int64_t)pd->prev);
            d_term = q16_div_round64((int64_t)c->kd * de, c->dt);
        }
        pd->prev = e;
        break;
    }
    pd->have_prev = true;
    /* |d_term| can reach 2^62 / dt; bound it so the int64 sum below cannot overflow */
    if (d_term > INT32_MAX) d_term = INT32_MAX;
    if (d_term < INT32_MIN) d_term = INT32_MIN;

    int64_t u = p_term + d_term + pd->integral;

    if (c->ki != 0) {
        /* I[k] = I[k-1] + ki*e*dt (rectangular integration), in output units */
        int64_t inc = q16_round_shift16((int64_t)q16_sat32(q16_round_shift16((int64_t)c->ki * e)) * c->dt);
        int64_t u_try = u + inc;
        /* conditional integration: integrate unless it pushes further into saturation */
        bool blocked = (u_try > c->out_max && inc > 0) || (u_try < c->out_min && inc < 0);
        if (!blocked) {
            int64_t i = (int64_t)pd->integral + inc;
            if (i > c->out_max) i = c->out_max;
            if (i < c->out_min) i = c->out_min;
            u += i - pd->integral;
            pd->integral = (q16_t)i;
        }
    }

    pd->saturated = (u > c->out_max) || (u < c->out_min);
    if (u > c->out_max) u = c->out_max;
    if (u < c->out_min) u = c->out_min;
    return (q16_t)u;
}
