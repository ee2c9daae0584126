/* discretise.h - recognition function: Q16.16 signals -> bin indices, action values, discretisation hash. */
#ifndef MFLC_DISCRETISE_H
#define MFLC_DISCRETISE_H

#include <stddef.h>
#include <stdint.h>

#include "fixp.h"
#include "mflc_err.h"

/*
 * THE DISCRETISATION CONTRACT (the Python host implements exactly the same; change both or neither)
 * ===============================================================================================
 * Quantisation of parameters: every axis parameter (min, max, step) is a Q16.16 int32,
 * raw = round_half_away_from_zero(value * 65536). Example: 0.2 -> 13107, 0.05 -> 3277, -1.0 -> -65536.
 *
 * Clusters are the GRID POINTS, not the intervals between them. An axis (min, max, step) has
 *     n = floor((max - min + floor(step / 2)) / step) + 1            (integer arithmetic on raw values)
 * points p_i = min + i * step (i = 0..n-1), and a value v belongs to the NEAREST point:
 *     i = floor((2 * (v - min) + step) / (2 * step))                  (int64, floor division)
 *     clamped to [0, n-1]
 * so values beyond either end fall into the edge bins, and a value exactly half-way between two points
 * goes to the upper one. Table 2.4 (x: -1.0..1.0 step 0.2) gives 11 bins centred on -1.0, -0.8, .., 1.0;
 * omega: -14..14 step 2 gives 15 bins; the action dx: -0.2..0.2 step 0.05 gives 9 actions.
 *
 * Why grid points rather than the 10 intervals:
 *   - the rest state of every experiment (x = 0, omega = 0, v = 0) is the centre of a bin, not the
 *     boundary between two bins, so sensor noise at rest does not flip the recognised state;
 *   - the action axes of the seed are lists of grid points (dx = -0.2 + 0.05 i, theta_T = -0.25 + 0.05 i,
 *     V_out = 0 + 20 i); using one definition for state and action axes gives one axis type, one
 *     serialisation and one hash, and the tables look like the seed's figures (values at grid points);
 *   - the grid is symmetric about 0 for symmetric ranges, so the knowledge is mirror-symmetric.
 *
 * Multi-axis state index: row-major, the FIRST axis is the most significant, the LAST varies fastest
 * (C order, numpy.ravel_multi_index default):  s = ((i0 * n1 + i1) * n2 + i2) ...
 * D1 state axes in order (x, omega): s = i_x * 15 + i_omega, 11 * 15 = 165 states.
 *
 * Discretisation hash: CRC-32 (crc32.h, zlib.crc32) over this byte string:
 *     byte 0      layout version, = 1
 *     byte 1      number of state axes  (Ns)
 *     byte 2      number of action axes (Na)
 *     byte 3      action order: 0 = grid order (action i is grid point i), 1 = centre-out
 *                 (disc_centre_out_bin: action 0 is the middle grid point, then alternately below and above)
 *     then for each state axis in order, then each action axis in order, 12 bytes:
 *         int32 min, int32 max, int32 step   (Q16.16 raw, little-endian, two's complement)
 * Length = 4 + 12 * (Ns + Na). Python: zlib.crc32(bytes([1, ns, na, order]) + b"".join(
 *     struct.pack("<iii", mn, mx, st) for (mn, mx, st) in state_axes + action_axes)).
 * The header bytes keep e.g. states (x, omega) + action (dx) distinct from state (x) + actions (omega, dx),
 * and a table learned with one action order from being flown with the other.
 */

/* Action orders of the hash's byte 3. */
#define DISC_ORDER_GRID 0u
#define DISC_ORDER_CENTRE_OUT 1u

/* Maximum number of axes accepted by the multi-axis functions and the hash. */
#define DISC_MAX_AXES 8u

/* One axis of a discretisation, Q16.16 raw values (see the contract above). */
typedef struct {
    q16_t min;
    q16_t max;
    q16_t step; /* > 0 */
} disc_axis_t;

/* Number of grid points of an axis; MFLC_ERR_ARG if step <= 0, max < min or n > 65535. */
MFLC_WARN_UNUSED int disc_axis_bins(const disc_axis_t *axis, uint32_t *n_out);

/* Bin (nearest grid point, clamped to the edge bins) of value v on an axis; MFLC_ERR_ARG if invalid.
 * Scaling and overflow: Q16.16 in; differences and the rounding division in int64, exact. */
MFLC_WARN_UNUSED int disc_axis_index(const disc_axis_t *axis, q16_t v, uint32_t *index_out);

/* Grid-point value p_i = min + i * step of bin i (the action value of action index i, e.g. dx = -0.2 +
 * 0.05 i); MFLC_ERR_RANGE if i >= n. Scaling and overflow: int64 product, saturated to Q16.16. */
MFLC_WARN_UNUSED int disc_axis_value(const disc_axis_t *axis, uint32_t i, q16_t *value_out);

/* Grid point of action index i in centre-out order over n points: with c = n / 2, action 0 is point c, then
 * c - 1, c + 1, c - 2, c + 2, ... (n = 11: 5, 4, 6, 3, 7, ..., 0, 10; n = 4: 2, 1, 3, 0). A greedy choice
 * among equal values (an unvisited state) then takes the middle point, e.g. a level attitude, not an edge.
 * MFLC_ERR_RANGE if i >= n. */
MFLC_WARN_UNUSED int disc_centre_out_bin(uint32_t n, uint32_t i, uint32_t *bin_out);

/* Number of states of a multi-axis space (product of bins); MFLC_ERR_RANGE if it exceeds 2^32-1. */
MFLC_WARN_UNUSED int disc_state_count(const disc_axis_t *axes, size_t n_axes, uint32_t *count_out);

/* Row-major state index of values[0..n_axes-1] (first axis most significant). */
MFLC_WARN_UNUSED int disc_state_index(const disc_axis_t *axes, size_t n_axes, const q16_t *values,
                                      uint32_t *index_out);

/* Discretisation hash (CRC-32 of the canonical serialisation above), grid action order. */
MFLC_WARN_UNUSED int disc_hash(const disc_axis_t *state_axes, size_t n_state, const disc_axis_t *action_axes,
                               size_t n_action, uint32_t *hash_out);

/* Discretisation hash with an action order (DISC_ORDER_*); MFLC_ERR_ARG for an unknown order. */
MFLC_WARN_UNUSED int disc_hash_ordered(const disc_axis_t *state_axes, size_t n_state,
                                       const disc_axis_t *action_axes, size_t n_action, uint8_t order,
                                       uint32_t *hash_out);

#endif /* MFLC_DISCRETISE_H */
