/* test_bxcan_timing.c - the bxCAN bit timing of the CAN image (firmware/port/stm32f405/bxcan_timing.c) for 8, 12,
 * 16 and 25 MHz crystals at 1 Mbit/s and 500 kbit/s, checked against RM0090's formula: bit rate =
 * PCLK1 / (BRP * (1 + BS1 + BS2)), sample point = (1 + BS1) / (1 + BS1 + BS2), with the register fields in range;
 * and no other valid timing has a sample point nearer 87.5%; and the fault confinement state read from CAN_ESR. */
#include <stdio.h>

#include "check.h"
#include "bxcan_timing.h"

/* The sample point nearest 87.5% over every valid (BRP, BS1, BS2) that gives the bit rate exactly. */
static unsigned best_error(uint32_t pclk, uint32_t rate)
{
    unsigned best = 1000;
    for (uint32_t brp = 1; brp <= 1024; brp++) {
        for (uint32_t bs1 = 1; bs1 <= 16; bs1++) {
            for (uint32_t bs2 = 1; bs2 <= 8; bs2++) {
                uint32_t n = 1 + bs1 + bs2;
                if (n < 8 || (uint64_t)brp * n * rate != pclk) {
                    continue;
                }
                unsigned sp = (1 + bs1) * 1000 / n;
                unsigned e = sp > 875 ? sp - 875 : 875 - sp;
                if (e < best) {
                    best = e;
                }
            }
        }
    }
    return best;
}

static void check_timing(uint32_t pclk, uint32_t rate, const char *what)
{
    bxcan_timing_t t;
    CHECK_EQ(bxcan_timing(pclk, rate, 875, &t), 0);
    uint32_t n = 1u + t.bs1 + t.bs2;
    CHECK((uint64_t)t.brp * n * rate == pclk); /* exact bit rate */
    CHECK(t.brp >= 1 && t.brp <= 1024 && t.bs1 >= 1 && t.bs1 <= 16 && t.bs2 >= 1 && t.bs2 <= 8);
    CHECK(t.sjw >= 1 && t.sjw <= 4 && t.sjw <= t.bs2);
    CHECK_EQ(t.sample_permille, (1u + t.bs1) * 1000u / n);
    unsigned err = t.sample_permille > 875 ? t.sample_permille - 875u : 875u - t.sample_permille;
    CHECK_EQ(err, best_error(pclk, rate));
    /* the register: SJW-1 [25:24], TS2 = BS2-1 [22:20], TS1 = BS1-1 [19:16], BRP-1 [9:0] */
    uint32_t btr = bxcan_btr(&t);
    CHECK_EQ((btr & 0x3FFu) + 1u, t.brp);
    CHECK_EQ(((btr >> 16) & 0xFu) + 1u, t.bs1);
    CHECK_EQ(((btr >> 20) & 0x7u) + 1u, t.bs2);
    CHECK_EQ(((btr >> 24) & 0x3u) + 1u, t.sjw);
    CHECK_EQ(btr & ~0x037F03FFu, 0u);
    printf("%-28s %8u Hz %7u bit/s: BRP %4u BS1 %2u BS2 %u SJW %u  %2u tq  sample point %u.%u%%\n", what, pclk, rate,
           t.brp, t.bs1, t.bs2, t.sjw, n, t.sample_permille / 10u, t.sample_permille % 10u);
}

int main(void)
{
    static const uint32_t crystals[] = {8000000u, 12000000u, 16000000u, 25000000u};
    static const uint32_t rates[] = {1000000u, 500000u};
    for (unsigned c = 0; c < 4; c++) {
        stm32_clock_plan_t plan;
        CHECK_EQ(stm32_clock_plan(crystals[c], &plan), 0);
        /* VCO input = HSE / M = 1 MHz (RM0090: 1-2 MHz), VCO = 336 MHz (100-432), SYSCLK 168, USB 48 MHz */
        CHECK_EQ(crystals[c] / plan.pllm, 1000000u);
        CHECK_EQ(1000000u * plan.plln, 336000000u);
        CHECK_EQ(plan.sysclk_hz, 168000000u);
        CHECK_EQ(1000000u * plan.plln / plan.pllq, 48000000u);
        CHECK_EQ(plan.pclk1_hz, 42000000u);
        for (unsigned r = 0; r < 2; r++) {
            char what[40];
            snprintf(what, sizeof what, "HSE %2u MHz via PLL (APB1)", (unsigned)(crystals[c] / 1000000u));
            check_timing(plan.pclk1_hz, rates[r], what);
            /* a board that clocks the CAN from the crystal directly (no PLL) */
            snprintf(what, sizeof what, "HSE %2u MHz direct", (unsigned)(crystals[c] / 1000000u));
            check_timing(crystals[c], rates[r], what);
        }
    }
    /* the CAN image's own setting: 42 MHz, 87.5% is not reachable; 85.7% (BRP 3, 14 tq) is the nearest */
    bxcan_timing_t t;
    CHECK_EQ(bxcan_timing(42000000u, 1000000u, 875, &t), 0);
    CHECK_EQ(t.sample_permille, 857);
    CHECK_EQ(bxcan_timing(16000000u, 1000000u, 875, &t), 0);
    CHECK_EQ(t.sample_permille, 875);
    /* a rate no prescaler reaches, a crystal the plan refuses */
    CHECK_EQ(bxcan_timing(42000000u, 999999u, 875, &t), -1);
    stm32_clock_plan_t p;
    CHECK_EQ(stm32_clock_plan(12500000u, &p), -1);
    CHECK_EQ(stm32_clock_plan(30000000u, &p), -1);
    /* TELEMETRY.can_state from CAN_ESR: bus-off wins over passive over warning; counters and LEC do not count */
    CHECK_EQ(bxcan_esr_state(0x00000000u), 1u); /* error active */
    CHECK_EQ(bxcan_esr_state(0x5F5F0070u), 1u); /* TEC = REC = 95, LEC 7: still active */
    CHECK_EQ(bxcan_esr_state(0x00600001u), 2u); /* TEC 96: EWGF */
    CHECK_EQ(bxcan_esr_state(0x00800003u), 3u); /* TEC 128: EPVF with EWGF */
    CHECK_EQ(bxcan_esr_state(0x80000003u), 3u); /* REC 128 */
    CHECK_EQ(bxcan_esr_state(0x00FF0007u), 4u); /* bus-off */
    CHECK_EQ(bxcan_esr_state(0x00000004u), 4u); /* BOFF alone (counters reset on recovery) */
    return CHECK_DONE();
}
