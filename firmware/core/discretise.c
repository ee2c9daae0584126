/* discretise.c - recognition function (nearest grid point bins, row-major index, hash); see discretise.h. */
#include "discretise.h"

#include "crc32.h"

/* The contract's formulas (discretise.h) in 32-bit unsigned arithmetic: a Cortex-M4 divides 32 bits in one
 * instruction, 64 bits in a library call of ~100 instructions (this ran several times per tick). For an axis
 * with max >= min and step > 0, span = max - min and d = v - min (v > min) are exact as uint32, and
 *     n - 1 = floor((span + floor(step / 2)) / step),
 *     i     = floor((2 d + step) / (2 step)) = floor((d + floor(step / 2)) / step)
 * (for even step both sides are the same fraction; for odd step the left numerator is odd and 2 step even,
 * so adding the 1 never reaches the next multiple). Only when span + step / 2 exceeds 32 bits (no axis of any
 * experiment: their Q16.16 spans are below 2^24) does a 64-bit division remain. */
static int axis_last(const disc_axis_t *axis, uint32_t *last_out)
{
    if (axis->step <= 0 || axis->max < axis->min) return MFLC_ERR_ARG;
    uint32_t span = (uint32_t)axis->max - (uint32_t)axis->min;
    uint32_t step = (uint32_t)axis->step;
    uint32_t half = step / 2u;
    uint32_t last;
    if (span <= UINT32_MAX - half) {
        last = (span + half) / step;
    } else {
        last = (uint32_t)fixp_udivmod64((uint64_t)span + half, step, NULL);
    }
    if (last > 65534u) return MFLC_ERR_ARG; /* n > 65535 */
    *last_out = last;
    return MFLC_OK;
}

/* Number of grid points of an axis. */
int disc_axis_bins(const disc_axis_t *axis, uint32_t *n_out)
{
    if (axis == NULL || n_out == NULL) return MFLC_ERR_ARG;
    uint32_t last;
    int rc = axis_last(axis, &last);
    if (rc != MFLC_OK) return rc;
    *n_out = last + 1u;
    return MFLC_OK;
}

/* Nearest grid point of v on a valid axis whose last index is `last` (one 32-bit division; none at the ends). */
static uint32_t axis_index(const disc_axis_t *axis, q16_t v, uint32_t last)
{
    if (v <= axis->min) return 0; /* 2 (v - min) + step <= step < 2 step */
    uint32_t d = (uint32_t)v - (uint32_t)axis->min;
    uint32_t span = (uint32_t)axis->max - (uint32_t)axis->min;
    if (d >= span) return last; /* i does not decrease with d and is n - 1 at d = span */
    uint32_t step = (uint32_t)axis->step;
    uint32_t half = step / 2u;
    uint32_t i = d <= UINT32_MAX - half ? (d + half) / step : (uint32_t)fixp_udivmod64((uint64_t)d + half, step, NULL);
    return i > last ? last : i;
}

/* Nearest grid point of v, clamped. */
int disc_axis_index(const disc_axis_t *axis, q16_t v, uint32_t *index_out)
{
    if (axis == NULL || index_out == NULL) return MFLC_ERR_ARG;
    uint32_t last;
    int rc = axis_last(axis, &last);
    if (rc != MFLC_OK) return rc;
    *index_out = axis_index(axis, v, last);
    return MFLC_OK;
}

/* Value of grid point i. */
int disc_axis_value(const disc_axis_t *axis, uint32_t i, q16_t *value_out)
{
    uint32_t n;
    int rc = disc_axis_bins(axis, &n);
    if (rc != MFLC_OK) return rc;
    if (value_out == NULL) return MFLC_ERR_ARG;
    if (i >= n) return MFLC_ERR_RANGE;
    *value_out = q16_sat32((int64_t)axis->min + (int64_t)i * axis->step);
    return MFLC_OK;
}

/* Centre-out action order: 0 -> c, odd i -> c - (i + 1) / 2, even i -> c + i / 2, with c = n / 2. */
int disc_centre_out_bin(uint32_t n, uint32_t i, uint32_t *bin_out)
{
    if (bin_out == NULL) return MFLC_ERR_ARG;
    if (i >= n) return MFLC_ERR_RANGE;
    uint32_t c = n / 2u;
    *bin_out = (i & 1u) != 0u ? c - (i + 1u) / 2u : c + i / 2u;
    return MFLC_OK;
}

/* Product of the bins of all axes. */
int disc_state_count(const disc_axis_t *axes, size_t n_axes, uint32_t *count_out)
{
    if (axes == NULL || count_out == NULL || n_axes == 0 || n_axes > DISC_MAX_AXES) return MFLC_ERR_ARG;
    uint64_t count = 1;
    for (size_t k = 0; k < n_axes; k++) {
        uint32_t n;
        int rc = disc_axis_bins(&axes[k], &n);
        if (rc != MFLC_OK) return rc;
        count *= n;
        if (count > UINT32_MAX) return MFLC_ERR_RANGE;
    }
    *count_out = (uint32_t)count;
    return MFLC_OK;
}

/* Row-major state index. */
int disc_state_index(const disc_axis_t *axes, size_t n_axes, const q16_t *values, uint32_t *index_out)
{
    if (axes == NULL || values == NULL || index_out == NULL || n_axes == 0 || n_axes > DISC_MAX_AXES) {
        return MFLC_ERR_ARG;
    }
    uint32_t s = 0;
    for (size_t k = 0; k < n_axes; k++) {
        uint32_t last;
        int rc = axis_last(&axes[k], &last);
        if (rc != MFLC_OK) return rc;
        /* s * n + i in 64 bits: a multiply, no division; more than 32 bits of states is an error */
        uint64_t next = (uint64_t)s * (last + 1u) + axis_index(&axes[k], values[k], last);
        if (next > UINT32_MAX) return MFLC_ERR_RANGE;
        s = (uint32_t)next;
    }
    *index_out = s;
    return MFLC_OK;
}

/* Append a little-endian int32 to the CRC. */
static uint32_t crc_le32(uint32_t crc, int32_t v)
{
    uint32_t u = (uint32_t)v;
    uint8_t b[4] = {(uint8_t)(u & 0xFFu), (uint8_t)((u >> 8) & 0xFFu), (uint8_t)((u >> 16) & 0xFFu),
                    (uint8_t)(u >> 24)};
    return crc32_update(crc, b, sizeof b);
}

/* Discretisation hash over the canonical serialisation. */
int disc_hash(const disc_axis_t *state_axes, size_t n_state, const disc_axis_t *action_axes, size_t n_action,
              uint32_t *hash_out)
{
    return disc_hash_ordered(state_axes, n_state, action_axes, n_action, DISC_ORDER_GRID, hash_out);
}

int disc_hash_ordered(const disc_axis_t *state_axes, size_t n_state, const disc_axis_t *action_axes,
                      size_t n_action, uint8_t order, uint32_t *hash_out)
{
    if (hash_out == NULL || n_state > DISC_MAX_AXES || n_action > DISC_MAX_AXES) return MFLC_ERR_ARG;
    if ((n_state > 0 && state_axes == NULL) || (n_action > 0 && action_axes == NULL)) return MFLC_ERR_ARG;
    if (order > DISC_ORDER_CENTRE_OUT) return MFLC_ERR_ARG;
    uint8_t hdr[4] = {1u, (uint8_t)n_state, (uint8_t)n_action, order};
    uint32_t crc = crc32_update(0u, hdr, sizeof hdr);
    for (size_t k = 0; k < n_state + n_action; k++) {
        const disc_axis_t *a = k < n_state ? &state_axes[k] : &action_axes[k - n_state];
        uint32_t n;
        int rc = disc_axis_bins(a, &n);
        if (rc != MFLC_OK) return rc;
        crc = crc_le32(crc, a->min);
        crc = crc_le32(crc, a->max);
        crc = crc_le32(crc, a->step);
    }
    *hash_out = crc;
    return MFLC_OK;
}
