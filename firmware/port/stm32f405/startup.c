/* startup.c - STM32F405 vector table, reset handler and fault handlers (no vendor start-up code).
 *
 * Reset_Handler copies .data and .ccmram from flash, zeroes .bss (not .noinit: the reset record survives
 * a reset), points VTOR at this table and calls main(). A fault or an unexpected exception records what
 * happened in the no-init reset record and resets the processor (port_reset_now); the next boot reports
 * it (port_boot_report). The interrupt numbers of the link come from the board (mflc_board.h).
 */
#include <stdint.h>

#include "port_internal.h"
#include "semihost.h"
#include "stm32f405_regs.h"

/* Symbols from stm32f405.ld. */
extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _siccm, _sccm, _eccm, _estack;

int main(void);
void Reset_Handler(void);
void Default_Handler(void);
void HardFault_Handler(void);
__attribute__((used)) void fault_entry(uint32_t *frame, uint32_t exc_return); /* used: only asm calls it */
void SysTick_Handler(void);
/* bxCAN FIFO 0 (bxcan.c, the CAN image); Default_Handler elsewhere (never enabled there) */
void CAN1_RX0_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
void CAN1_SCE_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
#define CAN1_RX0_IRQN 20
#define CAN1_SCE_IRQN 22

#define NUM_IRQS 82 /* STM32F405: IRQ 0 (WWDG) .. 81 (FPU) */

typedef void (*vector_fn)(void);

struct vector_table {
    uint32_t *initial_sp;
    vector_fn system[15]; /* Reset .. SysTick */
    vector_fn irq[NUM_IRQS];
};

/* Every IRQ defaults to Default_Handler, then the used ones are overridden (GNU range designator). */
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Woverride-init"
__attribute__((section(".isr_vector"), used)) const struct vector_table vector_table = {
    .initial_sp = &_estack,
    .system = {
        Reset_Handler,     /* 1 Reset */
        Default_Handler,   /* 2 NMI */
        HardFault_Handler, /* 3 HardFault */
        Default_Handler,   /* 4 MemManage (not enabled: escalates to HardFault) */
        Default_Handler,   /* 5 BusFault (idem) */
        Default_Handler,   /* 6 UsageFault (idem) */
        0, 0, 0, 0,        /* 7-10 reserved */
        Default_Handler,   /* 11 SVCall */
        Default_Handler,   /* 12 DebugMonitor */
        0,                 /* 13 reserved */
        Default_Handler,   /* 14 PendSV */
        SysTick_Handler,   /* 15 SysTick */
    },
    .irq = {
        [0 ... NUM_IRQS - 1] = Default_Handler,
        [MFLC_LINK_IRQN] = link_usart_isr,
        [CAN1_RX0_IRQN] = CAN1_RX0_IRQHandler,
        [CAN1_SCE_IRQN] = CAN1_SCE_IRQHandler,
#if MFLC_LINK_DMA
        [MFLC_LINK_DMA_RX_IRQN] = link_dma_rx_isr,
        [MFLC_LINK_DMA_TX_IRQN] = link_dma_tx_isr,
#endif
    },
};
#pragma GCC diagnostic pop

void Reset_Handler(void)
{
    uint32_t *src = &_sidata;
    for (uint32_t *dst = &_sdata; dst < &_edata;)
        *dst++ = *src++;
    src = &_siccm;
    for (uint32_t *dst = &_sccm; dst < &_eccm;)
        *dst++ = *src++;
    for (uint32_t *dst = &_sbss; dst < &_ebss;)
        *dst++ = 0;
    SCB_VTOR = (uint32_t)(uintptr_t)&vector_table;
    __asm__ volatile("dsb\n isb" ::: "memory");
    (void)main();
    semihost_exit(0);
    for (;;)
        __asm__ volatile("wfi");
}

/* Hand the stacked exception frame (MSP or PSP, per EXC_RETURN bit 2) to fault_entry(). Default_Handler
 * shares it: an exception nobody expects is a fault of the firmware. */
__attribute__((naked)) void HardFault_Handler(void)
{
    __asm__ volatile(
        "tst lr, #4\n"
        "ite eq\n"
        "mrseq r0, msp\n"
        "mrsne r0, psp\n"
        "mov r1, lr\n"
        "b fault_entry\n");
}

__attribute__((naked)) void Default_Handler(void)
{
    __asm__ volatile(
        "tst lr, #4\n"
        "ite eq\n"
        "mrseq r0, msp\n"
        "mrsne r0, psp\n"
        "mov r1, lr\n"
        "b fault_entry\n");
}

/* frame: r0 r1 r2 r3 r12 lr pc xpsr. A semihosting BKPT 0xAB without a debugger lands here (a debug event
 * escalated to HardFault; QEMU without -semihosting does not set HFSR.DEBUGEVT, so only the instruction is
 * checked): skip it, return -1 in r0 and remember that no host is present. Anything else is recorded
 * (pc, lr, CFSR, HFSR, BFAR, and the exception number in IPSR) and the processor resets. Nothing is printed
 * through semihosting here: without a debugger that BKPT would fault again and lock the core up. */
void fault_entry(uint32_t *frame, uint32_t exc_return)
{
    (void)exc_return;
    uint32_t pc = frame[6];
    if ((pc & 1u) == 0 && pc >= 0x08000000u && pc < 0x08100000u &&
        *(const volatile uint16_t *)(uintptr_t)pc == 0xBEABu) {
        SCB_HFSR = SCB_HFSR_DEBUGEVT; /* write 1 to clear (if set) */
        semihost_absent = 1;
        frame[0] = (uint32_t)-1;
        frame[6] = pc + 2u;
        return;
    }
    port_reset_now(PORT_RESET_FAULT, frame);
}
