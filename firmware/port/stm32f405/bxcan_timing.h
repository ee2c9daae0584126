/* bxcan_timing.h - bxCAN bit timing and the HSE clock plan of the STM32F405 (pure integer arithmetic, host-tested
 * in tests/c/test_bxcan_timing.c).
 *
 * RM0090 32.7.7: tq = (BRP + 1) * tPCLK1; one bit = SYNC_SEG (1 tq) + BS1 (TS1 + 1 tq) + BS2 (TS2 + 1 tq);
 * bit rate = PCLK1 / ((BRP + 1) * (3 + TS1 + TS2)); sample point = (1 + BS1) / (1 + BS1 + BS2). The fields below
 * are the segment lengths in tq (bs1 = TS1 + 1 ...) and the prescaler (brp = BRP + 1).
 */
#ifndef MFLC_BXCAN_TIMING_H
#define MFLC_BXCAN_TIMING_H

#include <stdint.h>

typedef struct {
    uint16_t brp;             /* prescaler 1..1024 */
    uint8_t bs1;              /* 1..16 tq */
    uint8_t bs2;              /* 1..8 tq */
    uint8_t sjw;              /* 1..4 tq (min(4, bs2)) */
    uint16_t sample_permille; /* (1 + bs1) * 1000 / (1 + bs1 + bs2) */
} bxcan_timing_t;

/* The exact timing of bitrate from pclk_hz whose sample point is nearest target_permille (875: CiA's 87.5%),
 * the most time quanta per bit among equals. Returns 0, or -1 if no prescaler divides the clock exactly. */
int bxcan_timing(uint32_t pclk_hz, uint32_t bitrate, uint16_t target_permille, bxcan_timing_t *out);

/* The CAN_BTR value of a timing (SILM = LBKM = 0). */
uint32_t bxcan_btr(const bxcan_timing_t *t);

/* The fault confinement state of a CAN_ESR value (RM0090 32.9.2: BOFF bit 2, EPVF bit 1, EWGF bit 0), as the
 * values of port.h's enum port_can_state: 4 bus-off, 3 error passive, 2 error warning, else 1 error active. */
uint8_t bxcan_esr_state(uint32_t esr);

/* The PLL plan from a crystal of hse_hz (1 MHz steps, 4..26 MHz): VCO input 1 MHz (M = HSE / 1 MHz), VCO 336 MHz,
 * SYSCLK 168 MHz (P = 2), 48 MHz (Q = 7), APB1 = HCLK / 4 = 42 MHz (the bxCAN clock). */
typedef struct {
    uint8_t pllm;
    uint16_t plln;
    uint8_t pllp; /* divider 2 */
    uint8_t pllq;
    uint32_t sysclk_hz, pclk1_hz;
} stm32_clock_plan_t;

/* Returns 0, or -1 for a crystal the plan cannot use. */
int stm32_clock_plan(uint32_t hse_hz, stm32_clock_plan_t *out);

#endif /* MFLC_BXCAN_TIMING_H */
