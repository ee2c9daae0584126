/* The plants' inner integration loops in C, for lockstep loops that step them 10^5-10^7 times.
 *
 * Each function is the loop of a Python method written out with the same double-precision operations in the
 * same order, so it gives the same bits: hil_sim/plants/cart_pendulum.py CartPendulum.step_fast (RK4 and the
 * soft constraints) and hil_sim/plants/quadrotor.py Quadrotor.step (the substeps). Built without contraction of
 * a*b+c into fused multiply-adds (-ffp-contract=off) and without builtins (-fno-builtin: sin and cos are the C
 * library's, as Python's math module calls them, never folded into sincos), on a target whose double arithmetic
 * is IEEE binary64 (x86-64 SSE2, AArch64). tests/python/test_plants_native.py compares both paths bit for bit.
 *
 * Built by tools/build.sh as build/native-release/libmflc_plants.so; hil_sim/plants/native.py loads it. Host
 * code, not firmware: doubles and libm are what the Python reference uses. */
#include <math.h>
#include <stdint.h>

/* ------------------------------------------------------------------------------------ cart-pendulum */

/* What does not change between steps of one plant (CartPendulum._k, the step, the constraints). */
typedef struct {
    double a11, a22, mL, mLg, kv, kd_tot, c; /* CartPendulum._k */
    double h;                                 /* dt_s / substeps, as Python computes it */
    double lp;                                /* pole length */
    double lo, hi;                            /* cart interval (has_interval) */
    int32_t substeps;
    int32_t has_interval;
    int32_t n_boxes;
    int32_t pad;
    const double *boxes; /* n_boxes x (x_min, x_max, height_min, height_max) */
    double *st;          /* (x, xd, th, w) in and out, then th wrapped to (-pi, pi] (wrap_angle) */
} mflc_cart_k;

static const double PI = 3.141592653589793; /* math.pi */

/* cart_pendulum.wrap_angle */
static double wrap_angle(double th)
{
    double w = PI - fmod(PI - th, 2.0 * PI);
    if (w <= -PI) {
        w += 2.0 * PI;
    } else if (w > PI) {
        w -= 2.0 * PI;
    }
    return w;
}

enum { CART_OK = 0, CART_CONSTRAINT_CART = 1, CART_CONSTRAINT_TIP = 2 };

/* The constants of the equations of motion over one control period (CartPendulum._k and the held voltage). */
typedef struct {
    double a11, a22, a1122, mL, mLg, kd_tot, c, kvv;
} cart_dyn;

/* The cart's and the pole's accelerations (*a, *b) at the pole angle's sine and cosine (sn, cs) and the
 * velocities (xd, w): the 2x2 mass matrix solved by Cramer's rule, the operations of the Python loop's stage. */
static inline void cart_accel(const cart_dyn *d, double sn, double cs, double xd, double w, double *a, double *b)
{
    const double a12 = d->mL * cs;
    const double r1 = d->kvv - d->kd_tot * xd + d->mL * w * w * sn;
    const double r2 = d->mLg * sn - d->c * w;
    const double det = d->a1122 - a12 * a12;
    *a = (d->a22 * r1 - a12 * r2) / det;
    *b = (d->a11 * r2 - a12 * r1) / det;
}

/* One control period at the held voltage v (already saturated) on k->st. Returns the first soft constraint hit
 * at a substep's end (0 none, 1 cart, 2 tip). */
int mflc_cart_step(const mflc_cart_k *k, double v)
{
    double *st = k->st;
    double x = st[0], xd = st[1], th = st[2], w = st[3];
    const double h = k->h;
    const double hh = 0.5 * h, h6 = h / 6.0;
    const cart_dyn d = {k->a11, k->a22, k->a11 * k->a22, k->mL, k->mLg, k->kd_tot, k->c, k->kv * v};
    const int has_constraints = k->has_interval || k->n_boxes > 0;
    int constraint = CART_OK;
    double sn0 = sin(th), cs0 = cos(th);
    for (int32_t i = 0; i < k->substeps; i++) {
        double a1, b1, a2, b2, a3, b3, a4, b4; /* RK4's four stages */
        cart_accel(&d, sn0, cs0, xd, w, &a1, &b1);
        const double xd2 = xd + hh * a1, w2 = w + hh * b1;
        cart_accel(&d, sin(th + hh * w), cos(th + hh * w), xd2, w2, &a2, &b2);
        const double xd3 = xd + hh * a2, w3 = w + hh * b2;
        cart_accel(&d, sin(th + hh * w2), cos(th + hh * w2), xd3, w3, &a3, &b3);
        const double xd4 = xd + h * a3, w4 = w + h * b3;
        cart_accel(&d, sin(th + h * w3), cos(th + h * w3), xd4, w4, &a4, &b4);
        x += h6 * (xd + 2.0 * xd2 + 2.0 * xd3 + xd4);
        th += h6 * (w + 2.0 * w2 + 2.0 * w3 + w4);
        xd += h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4);
        w += h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4);
        sn0 = sin(th);
        cs0 = cos(th);
        if (has_constraints && constraint == CART_OK) {
            if (k->has_interval && !(k->lo < x && x < k->hi)) {
                constraint = CART_CONSTRAINT_CART;
            } else {
                const double tx = x + k->lp * sn0, ty = k->lp * cs0;
                for (int32_t b = 0; b < k->n_boxes; b++) {
                    const double *bx = &k->boxes[4 * b];
                    if (bx[0] < tx && tx < bx[1] && bx[2] < ty && ty < bx[3]) {
                        constraint = CART_CONSTRAINT_TIP;
                        break;
                    }
                }
            }
        }
    }
    st[0] = x;
    st[1] = xd;
    st[2] = th;
    st[3] = w;
    st[4] = wrap_angle(th);
    return constraint;
}

/* ---------------------------------------------------------------------------------------- quadrotor */

/* s: the vehicle's attributes the substeps change, in this order, then on_ground and hard_landing (0.0 / 1.0) */
enum { Q_ROLL, Q_PITCH, Q_YAW, Q_ROLL_RATE, Q_PITCH_RATE, Q_YAW_RATE, Q_THRUST, Q_X, Q_Y, Q_Z, Q_VX, Q_VY, Q_VZ,
       Q_ON_GROUND, Q_HARD_LANDING, Q_N };
/* k: the constants Quadrotor.step computes before its loop and the parameters it reads in it */
enum { K_H, K_MOTOR_ALPHA, K_WN, K_ZETA, K_WNY, K_ZY, K_G, K_M, K_ATT_RATE_MAX, K_YAW_RATE_MAX, K_HARD_LANDING,
       K_DRAG_LIN_XY, K_DRAG_QUAD_XY, K_DRAG_LIN_Z, K_DRAG_QUAD_Z, K_DRAG, K_SUBSTEPS, K_N };
/* in: this step's targets, thrust command and disturbance (has_dist 0.0 / 1.0) */
enum { I_ROLL, I_PITCH, I_YAW, I_T_CMD, I_DX, I_DY, I_DZ, I_HAS_DIST, I_N };

static double clip(double v, double lim)
{
    return v > lim ? lim : (v < -lim ? -lim : v);
}

/* quadrotor.wrap_pi */
static double wrap_pi(double a)
{
    double w = fmod(a + PI, 2.0 * PI);
    if (w <= 0.0) {
        w += 2.0 * PI;
    }
    return w - PI;
}

void mflc_quad_substeps(double *s, const double *k, const double *in)
{
    const double h = k[K_H], wn = k[K_WN], zeta = k[K_ZETA], wny = k[K_WNY], zy = k[K_ZY];
    const int drag = k[K_DRAG] != 0.0, has_dist = in[I_HAS_DIST] != 0.0;
    const int32_t substeps = (int32_t)k[K_SUBSTEPS];
    double roll = s[Q_ROLL], pitch = s[Q_PITCH], yaw = s[Q_YAW];
    double roll_rate = s[Q_ROLL_RATE], pitch_rate = s[Q_PITCH_RATE], yaw_rate = s[Q_YAW_RATE];
    double thrust = s[Q_THRUST], x = s[Q_X], y = s[Q_Y], z = s[Q_Z], vx = s[Q_VX], vy = s[Q_VY], vz = s[Q_VZ];
    int on_ground = s[Q_ON_GROUND] != 0.0, hard_landing = 0;
    for (int32_t i = 0; i < substeps; i++) {
        double acc;
        if (on_ground) {
            roll = pitch = roll_rate = pitch_rate = 0.0;
        } else {
            acc = wn * wn * (in[I_ROLL] - roll) - 2.0 * zeta * wn * roll_rate;
            roll_rate = clip(roll_rate + acc * h, k[K_ATT_RATE_MAX]);
            acc = wn * wn * (in[I_PITCH] - pitch) - 2.0 * zeta * wn * pitch_rate;
            pitch_rate = clip(pitch_rate + acc * h, k[K_ATT_RATE_MAX]);
            roll += roll_rate * h;
            pitch += pitch_rate * h;
        }
        acc = wny * wny * wrap_pi(in[I_YAW] - yaw) - 2.0 * zy * wny * yaw_rate;
        yaw_rate = clip(yaw_rate + acc * h, k[K_YAW_RATE_MAX]);
        yaw = wrap_pi(yaw + yaw_rate * h);
        thrust += (in[I_T_CMD] - thrust) * k[K_MOTOR_ALPHA];
        const double sr = sin(roll), cr = cos(roll);
        const double sp = sin(pitch), cp = cos(pitch);
        const double sy = sin(yaw), cy = cos(yaw);
        const double f = thrust / k[K_M];
        double ax = -f * (cy * sp * cr + sy * sr);
        double ay = -f * (sy * sp * cr - cy * sr);
        double az = k[K_G] - f * cp * cr;
        if (drag) {
            ax -= (k[K_DRAG_LIN_XY] + k[K_DRAG_QUAD_XY] * fabs(vx)) * vx;
            ay -= (k[K_DRAG_LIN_XY] + k[K_DRAG_QUAD_XY] * fabs(vy)) * vy;
            az -= (k[K_DRAG_LIN_Z] + k[K_DRAG_QUAD_Z] * fabs(vz)) * vz;
        }
        if (has_dist && !on_ground) {
            ax += in[I_DX];
            ay += in[I_DY];
            az += in[I_DZ];
        }
        if (on_ground) {
            if (az < 0.0) { /* net upward force: lift off */
                on_ground = 0;
            } else {
                continue;
            }
        }
        vx += ax * h;
        vy += ay * h;
        vz += az * h;
        x += vx * h;
        y += vy * h;
        z += vz * h;
        if (z >= 0.0) { /* touch down */
            if (vz > k[K_HARD_LANDING]) {
                hard_landing = 1;
            }
            z = 0.0;
            vx = vy = vz = 0.0;
            on_ground = 1;
        }
    }
    s[Q_ROLL] = roll;
    s[Q_PITCH] = pitch;
    s[Q_YAW] = yaw;
    s[Q_ROLL_RATE] = roll_rate;
    s[Q_PITCH_RATE] = pitch_rate;
    s[Q_YAW_RATE] = yaw_rate;
    s[Q_THRUST] = thrust;
    s[Q_X] = x;
    s[Q_Y] = y;
    s[Q_Z] = z;
    s[Q_VX] = vx;
    s[Q_VY] = vy;
    s[Q_VZ] = vz;
    s[Q_ON_GROUND] = on_ground ? 1.0 : 0.0;
    s[Q_HARD_LANDING] = hard_landing ? 1.0 : 0.0;
}
