/* control_d3.c - D3 merger agent: compound control knowledge (eq. 4.7-4.9) and action selection. */
#include "control.h"

#include <stddef.h>

/* Q_All(a) = min_n Q_n(a), K(a) = argmin_n (ties lowest n); action = argmax_a Q_All (ties lowest a); with
 * mirror_nt, entry a of the outputs is action d3_mirror(a, n_actions, mirror_nt). */
uint32_t d3_mirror(uint32_t a, uint32_t n_actions, uint32_t n_minor)
{
    return n_minor ? n_actions - n_minor - a + 2u * (a % n_minor) : a;
}

int d3_merge(const int16_t *const *rows, uint32_t n_agents, uint32_t n_actions, uint32_t mirror_nt,
             uint32_t *action_out, uint32_t *source_out, int16_t *q_all_out, uint8_t *k_out)
{
    if (rows == NULL || action_out == NULL || source_out == NULL || n_agents == 0u || n_agents > D3_MAX_AGENTS ||
        n_actions == 0u || (mirror_nt && n_actions % mirror_nt)) {
        return MFLC_ERR_ARG;
    }
    for (uint32_t n = 0u; n < n_agents; n++) {
        if (rows[n] == NULL) return MFLC_ERR_ARG;
    }
    uint32_t best_a = 0u, best_k = 0u;
    int16_t best_q = 0;
    for (uint32_t a = 0u; a < n_actions; a++) {
        uint32_t kmin = 0u, m = d3_mirror(a, n_actions, mirror_nt);
        int16_t qmin = rows[0][m];
        for (uint32_t n = 1u; n < n_agents; n++) {
            if (rows[n][m] < qmin) { /* strict: the lowest agent index wins a tie */
                qmin = rows[n][m];
                kmin = n;
            }
        }
        if (q_all_out != NULL) q_all_out[a] = qmin;
        if (k_out != NULL) k_out[a] = (uint8_t)kmin;
        if (a == 0u || qmin > best_q) {
            best_q = qmin;
            best_a = a;
            best_k = kmin;
        }
    }
    *action_out = best_a;
    *source_out = best_k;
    return MFLC_OK;
}
