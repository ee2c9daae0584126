/* pd.h - PD / PID controller in Q16.16 with output saturation and conditional-integration anti-windup. */
#ifndef MFLC_PD_H
#define MFLC_PD_H

#include <stdbool.h>
#include <stdint.h>

#include "fixp.h"
#include "mflc_err.h"

/* Where the derivative term comes from. */
enum pd_deriv {
    /* D = -kd * measurement_rate: the rate is measured (HIL sensor frame carries velocities). Preferred:
     * no differentiation noise and no derivative kick on setpoint changes. */
    PD_DERIV_RATE = 0,
    /* D = -kd * (y[k] - y[k-1]) / dt: finite difference of the measurement (no setpoint kick). */
    PD_DERIV_MEASUREMENT = 1,
    /* D = kd * (e[k] - e[k-1]) / dt: finite difference of the error e = setpoint - measurement. */
    PD_DERIV_ERROR = 2,
};

/* Configuration. Gains are Q16.16 in output units per input unit (e.g. V/m, V/(m/s), V/(m s)). */
typedef struct {
    q16_t kp;         /* proportional gain */
    q16_t ki;         /* integral gain (0: pure PD, the integrator is never touched) */
    q16_t kd;         /* derivative gain */
    q16_t dt;         /* sample period [s], > 0 (0.01 s at 100 Hz = Q16_RATIO(1, 100) = 655) */
    q16_t out_min;    /* output saturation, out_min <= out_max */
    q16_t out_max;
    uint8_t deriv;    /* enum pd_deriv */
} pd_config_t;

/* Controller state. */
typedef struct {
    pd_config_t cfg;
    q16_t integral;   /* integral term (already multiplied by ki) in output units, within [out_min, out_max] */
    q16_t prev;       /* previous measurement or error for the finite-difference modes */
    bool have_prev;   /* false on the first step after init/reset: finite-difference D is 0 */
    bool saturated;   /* last output was clipped */
} pd_t;

/* Initialise from a configuration; MFLC_ERR_ARG if dt <= 0, out_min > out_max or deriv unknown. */
MFLC_WARN_UNUSED int pd_init(pd_t *pd, const pd_config_t *cfg);

/* One control step: u = kp*e + I + D, e = setpoint - measurement, saturated to [out_min, out_max].
 * Scaling and overflow: Q16.16 in and out. Each product (kp*e, kd*rate, ki*e) is formed exactly in
 * int64 (Q32.32) and rounded to Q16.16 (<= 0.5 LSB each); the sum is accumulated in int64 and saturated
 * once. Finite-difference D divides the int64 product kd*delta by dt (rounded). The integral term
 * I += round(round(ki*e) * dt) is kept in output units, clamped to the output limits, and frozen while
 * the output is saturated in the direction the increment would push (conditional integration).
 * Error vs exact real arithmetic on the same quantised gains and inputs, unsaturated, ki = 0: <= 1 LSB
 * (two products each rounded to <= 0.5 LSB; tests/c/test_pd.c asserts <= 2 LSB over random inputs). */
q16_t pd_step(pd_t *pd, q16_t setpoint, q16_t measurement, q16_t measurement_rate);

/* Clear the integrator and derivative history (configuration kept). */
void pd_reset(pd_t *pd);

#endif /* MFLC_PD_H */
