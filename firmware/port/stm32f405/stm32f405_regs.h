/* stm32f405_regs.h - the few STM32F405 and Cortex-M4 registers this port touches.
 *
 * Written from the reference manual (RM0090) and the ARMv7-M architecture reference manual; only
 * addresses and bit positions, no vendor header. Private to firmware/port/stm32f405/.
 */
#ifndef MFLC_STM32F405_REGS_H
#define MFLC_STM32F405_REGS_H

#include <stdint.h>

#define MMIO32(addr) (*(volatile uint32_t *)(uintptr_t)(addr))

/* ---- Cortex-M4 system control space ---- */
#define SCB_ICSR          MMIO32(0xE000ED04u)
#define SCB_ICSR_PENDSTSET (1u << 26)
#define SCB_VTOR          MMIO32(0xE000ED08u)
#define SCB_AIRCR         MMIO32(0xE000ED0Cu)
#define SCB_SHPR3         MMIO32(0xE000ED20u)
#define SCB_CFSR          MMIO32(0xE000ED28u)
#define SCB_HFSR          MMIO32(0xE000ED2Cu)
#define SCB_HFSR_DEBUGEVT (1u << 31)
#define SCB_MMFAR         MMIO32(0xE000ED34u)
#define SCB_BFAR          MMIO32(0xE000ED38u)

#define SYST_CSR          MMIO32(0xE000E010u)
#define SYST_RVR          MMIO32(0xE000E014u)
#define SYST_CVR          MMIO32(0xE000E018u)
#define SYST_CSR_ENABLE    (1u << 0)
#define SYST_CSR_TICKINT   (1u << 1)
#define SYST_CSR_CLKSOURCE (1u << 2) /* 1: processor clock (HCLK) */

#define NVIC_ISER(n)      MMIO32(0xE000E100u + 4u * (n))
#define NVIC_IPR_BYTE(irq) (*(volatile uint8_t *)(uintptr_t)(0xE000E400u + (irq)))

/* ---- Flash interface (RM0090 3.9) ---- */
#define FLASH_ACR         MMIO32(0x40023C00u)
#define FLASH_ACR_LATENCY_MASK 0x7u
#define FLASH_ACR_PRFTEN  (1u << 8)
#define FLASH_ACR_ICEN    (1u << 9)
#define FLASH_ACR_DCEN    (1u << 10)

/* ---- Reset and clock control (RM0090 7.3) ---- */
#define RCC_BASE          0x40023800u
#define RCC_CR            MMIO32(RCC_BASE + 0x00u)
#define RCC_CR_HSION      (1u << 0)
#define RCC_CR_PLLON      (1u << 24)
#define RCC_PLLCFGR       MMIO32(RCC_BASE + 0x04u)
#define RCC_PLLCFGR_PLLM_SHIFT 0  /* [5:0]  input divider, VCO input = PLL input / M */
#define RCC_PLLCFGR_PLLN_SHIFT 6  /* [14:6] VCO multiplier */
#define RCC_PLLCFGR_PLLP_SHIFT 16 /* [17:16] 00 = /2 */
#define RCC_PLLCFGR_PLLSRC (1u << 22) /* 0: HSI */
#define RCC_PLLCFGR_PLLQ_SHIFT 24 /* [27:24] */
#define RCC_PLLCFGR_FIELDS 0x0F437FFFu /* PLLQ | PLLSRC | PLLP | PLLN | PLLM */
#define RCC_CFGR          MMIO32(RCC_BASE + 0x08u)
#define RCC_CFGR_SW_MASK  0x3u
#define RCC_CFGR_SW_PLL   0x2u
#define RCC_CFGR_SWS_MASK (0x3u << 2)
#define RCC_CFGR_SWS_PLL  (0x2u << 2)
#define RCC_CFGR_HPRE_SHIFT  4  /* [7:4]  0xxx: AHB = SYSCLK */
#define RCC_CFGR_PPRE1_SHIFT 10 /* [12:10] 101: APB1 = HCLK / 4 */
#define RCC_CFGR_PPRE2_SHIFT 13 /* [15:13] 100: APB2 = HCLK / 2 */
#define RCC_CFGR_BUS_MASK ((0xFu << 4) | (0x7u << 10) | (0x7u << 13))
#define RCC_AHB1ENR       MMIO32(RCC_BASE + 0x30u)
#define RCC_AHB1ENR_GPIOAEN (1u << 0)
#define RCC_APB2ENR       MMIO32(RCC_BASE + 0x44u)
#define RCC_APB2ENR_USART1EN (1u << 4)

/* ---- GPIO port A (RM0090 8.4) ---- */
#define GPIOA_BASE        0x40020000u
#define GPIOA_MODER       MMIO32(GPIOA_BASE + 0x00u)
#define GPIOA_OSPEEDR     MMIO32(GPIOA_BASE + 0x08u)
#define GPIOA_PUPDR       MMIO32(GPIOA_BASE + 0x0Cu)
#define GPIOA_AFRH        MMIO32(GPIOA_BASE + 0x24u)

/* ---- USART1 (RM0090 30.6), on APB2 ---- */
#define USART1_BASE       0x40011000u
#define USART1_SR         MMIO32(USART1_BASE + 0x00u)
#define USART1_DR         MMIO32(USART1_BASE + 0x04u)
#define USART1_BRR        MMIO32(USART1_BASE + 0x08u)
#define USART1_CR1        MMIO32(USART1_BASE + 0x0Cu)
#define USART1_CR2        MMIO32(USART1_BASE + 0x10u)
#define USART1_CR3        MMIO32(USART1_BASE + 0x14u)
#define USART_SR_ORE      (1u << 3)
#define USART_SR_RXNE     (1u << 5)
#define USART_SR_TC       (1u << 6)
#define USART_SR_TXE      (1u << 7)
#define USART_CR1_RE      (1u << 2)
#define USART_CR1_TE      (1u << 3)
#define USART_CR1_RXNEIE  (1u << 5)
#define USART_CR1_UE      (1u << 13)
#define USART1_IRQN       37u

#endif /* MFLC_STM32F405_REGS_H */
