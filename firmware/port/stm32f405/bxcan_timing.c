/* bxcan_timing.c - bxCAN bit timing and the HSE clock plan (see bxcan_timing.h). */
#include "bxcan_timing.h"

int bxcan_timing(uint32_t pclk_hz, uint32_t bitrate, uint16_t target_permille, bxcan_timing_t *out)
{
    if (bitrate == 0u || pclk_hz == 0u) {
        return -1;
    }
    int found = 0;
    uint32_t best_err = 0xFFFFFFFFu;
    /* most quanta first (finer resynchronisation), 25 = 1 + 16 + 8 down to 8 */
    for (uint32_t n = 25u; n >= 8u; n--) {
        uint64_t per = (uint64_t)bitrate * n;
        if (pclk_hz % per != 0u) {
            continue;
        }
        uint64_t brp = pclk_hz / per;
        if (brp < 1u || brp > 1024u) {
            continue;
        }
        for (uint32_t bs2 = 1u; bs2 <= 8u; bs2++) {
            uint32_t bs1 = n - 1u - bs2;
            if (bs1 < 1u || bs1 > 16u) {
                continue;
            }
            uint32_t sp = (1u + bs1) * 1000u / n;
            uint32_t err = sp > target_permille ? sp - target_permille : target_permille - sp;
            if (err < best_err) {
                best_err = err;
                out->brp = (uint16_t)brp;
                out->bs1 = (uint8_t)bs1;
                out->bs2 = (uint8_t)bs2;
                out->sjw = (uint8_t)(bs2 < 4u ? bs2 : 4u);
                out->sample_permille = (uint16_t)sp;
                found = 1;
            }
        }
    }
    return found ? 0 : -1;
}

uint32_t bxcan_btr(const bxcan_timing_t *t)
{
    return ((uint32_t)(t->sjw - 1u) << 24) | ((uint32_t)(t->bs2 - 1u) << 20) | ((uint32_t)(t->bs1 - 1u) << 16) |
           (uint32_t)(t->brp - 1u);
}

int stm32_clock_plan(uint32_t hse_hz, stm32_clock_plan_t *out)
{
    if (hse_hz % 1000000u != 0u || hse_hz < 4000000u || hse_hz > 26000000u) {
        return -1; /* RM0090: HSE 4-26 MHz; VCO input 1 MHz needs whole MHz */
    }
    out->pllm = (uint8_t)(hse_hz / 1000000u);
    out->plln = 336u;
    out->pllp = 2u;
    out->pllq = 7u;
    out->sysclk_hz = 1000000u * out->plln / out->pllp;
    out->pclk1_hz = out->sysclk_hz / 4u;
    return 0;
}

uint8_t bxcan_esr_state(uint32_t esr)
{
    if (esr & 0x4u) {
        return 4u; /* BOFF */
    }
    if (esr & 0x2u) {
        return 3u; /* EPVF */
    }
    return (esr & 0x1u) ? 2u : 1u; /* EWGF */
}
