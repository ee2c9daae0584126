/* discretise.c - recognition function (nearest grid point bins, row-major index, hash); see discretise.h. */
#include "discretise.h"

#include "crc32.h"

/* Floor division of int64 by a positive int64. */
static int64_t floor_div_pos(int64_t n, int64_t d)
{
    int64_t q = n / d;
    if ((n % d) != 0 && n < 0) q -= 1;
    return q;
}

/* Number of grid points of an axis. */
int disc_axis_bins(const disc_axis_t *axis, uint32_t *n_out)
{
    if (axis == NULL || n_out == NULL) return MFLC_ERR_ARG;
    if (axis->step <= 0 || axis->max < axis->min) return MFLC_ERR_ARG;
    int64_t span = (int64_t)axis->max - (int64_t)axis->min;
    int64_t n = (span + axis->step / 2) / axis->step + 1;
    if (n > 65535) return MFLC_ERR_ARG;
    *n_out = (uint32_t)n;
    return MFLC_OK;
}

/* Nearest grid point of v, clamped. */
int disc_axis_index(const disc_axis_t *axis, q16_t v, uint32_t *index_out)
{
    uint32_t n;
    int rc = disc_axis_bins(axis, &n);
    if (rc != MFLC_OK) return rc;
    if (index_out == NULL) return MFLC_ERR_ARG;
    /* i = floor((2 (v - min) + step) / (2 step)) */
    int64_t i = floor_div_pos(2 * ((int64_t)v - (int64_t)axis->min) + axis->step, 2 * (int64_t)axis->step);
    if (i < 0) i = 0;
    if (i > (int64_t)n - 1) i = (int64_t)n - 1;
    *index_out = (uint32_t)i;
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
    uint64_t s = 0;
    for (size_t k = 0; k < n_axes; k++) {
        uint32_t n, i;
        int rc = disc_axis_bins(&axes[k], &n);
        if (rc != MFLC_OK) return rc;
        rc = disc_axis_index(&axes[k], values[k], &i);
        if (rc != MFLC_OK) return rc;
        s = s * n + i;
        if (s > UINT32_MAX) return MFLC_ERR_RANGE;
    }
    *index_out = (uint32_t)s;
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
    if (hash_out == NULL || n_state > DISC_MAX_AXES || n_action > DISC_MAX_AXES) return MFLC_ERR_ARG;
    if ((n_state > 0 && state_axes == NULL) || (n_action > 0 && action_axes == NULL)) return MFLC_ERR_ARG;
    uint8_t hdr[4] = {1u, (uint8_t)n_state, (uint8_t)n_action, 0u};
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
