/* bxcan.c - the STM32F405 image whose link is CAN1 through the bxCAN controller (mflc_fw_can.elf), for a board
 * with a crystal and a CAN transceiver. The board file (firmware/boards/<board>.toml, mflc_board.h) names the
 * crystal (hse_hz; bxCAN needs it: the HSI's +-1 % is outside CAN's oscillator tolerance) and the CAN1 pins
 * ([can]); the build names the bus: MFLC_CAN_BITRATE (1000000 or 500000) and MFLC_CAN_NODE (1..7).
 *
 *   clock   port_stm32f405.c's: HSE -> PLL, SYSCLK 168 MHz, APB1 42 MHz (bxcan_timing.h). A crystal that did not
 *           start leaves the PLL on the HSI (reported as a TEXT CLOCK warning): CAN then stays off;
 *   timing  from bxcan_timing() at the configured rate, sample point nearest 87.5%;
 *   filter  bank 0, 32-bit mask: standard data frames whose node bits are this node, to FIFO 0;
 *   receive the FIFO 0 message-pending interrupt copies frames into a ring the main loop reads;
 *   send    the first empty mailbox, chronological priority (TXFP), so a transfer's segments leave in order;
 *   errors  automatic bus-off recovery (ABOM) and retransmission; the status-change interrupt counts each entry
 *           into bus-off; port_can_status() gives TEC, REC and the state (bxcan_esr_state()) for TELEMETRY.
 * Not runnable in QEMU (no bxCAN model): there mflc_fw_slcan.elf runs the same CAN layer over the USART.
 */
#include "port.h"

#include "bxcan_timing.h"
#include "port_internal.h"
#include "stm32f405_regs.h"

#if !MFLC_BOARD_HSE_HZ
#error "the CAN image needs a board with a crystal (hse_hz in its board file)"
#endif
#if !defined(MFLC_CAN_UNIT) || MFLC_CAN_UNIT != 1
#error "the CAN image drives CAN1: the board file's [can] pins must be CAN1's (PA11/PA12, PB8/PB9 or PD0/PD1)"
#endif
#ifndef MFLC_CAN_BITRATE
#define MFLC_CAN_BITRATE 1000000u
#endif
#ifndef MFLC_CAN_NODE
#define MFLC_CAN_NODE 1u
#endif

/* the USART of the board stays the serial link's: its bytes wake the main loop at a COBS delimiter */
const uint8_t port_link_wake_byte = 0x00u;

#define CAN1_BASE 0x40006400u
#define CAN_MCR MMIO32(CAN1_BASE + 0x000u)
#define CAN_MSR MMIO32(CAN1_BASE + 0x004u)
#define CAN_TSR MMIO32(CAN1_BASE + 0x008u)
#define CAN_RF0R MMIO32(CAN1_BASE + 0x00Cu)
#define CAN_IER MMIO32(CAN1_BASE + 0x014u)
#define CAN_ESR MMIO32(CAN1_BASE + 0x018u)
#define CAN_BTR MMIO32(CAN1_BASE + 0x01Cu)
#define CAN_TIR(n) MMIO32(CAN1_BASE + 0x180u + 0x10u * (n))
#define CAN_TDTR(n) MMIO32(CAN1_BASE + 0x184u + 0x10u * (n))
#define CAN_TDLR(n) MMIO32(CAN1_BASE + 0x188u + 0x10u * (n))
#define CAN_TDHR(n) MMIO32(CAN1_BASE + 0x18Cu + 0x10u * (n))
#define CAN_RI0R MMIO32(CAN1_BASE + 0x1B0u)
#define CAN_RDT0R MMIO32(CAN1_BASE + 0x1B4u)
#define CAN_RDL0R MMIO32(CAN1_BASE + 0x1B8u)
#define CAN_RDH0R MMIO32(CAN1_BASE + 0x1BCu)
#define CAN_FMR MMIO32(CAN1_BASE + 0x200u)
#define CAN_FM1R MMIO32(CAN1_BASE + 0x204u)
#define CAN_FS1R MMIO32(CAN1_BASE + 0x20Cu)
#define CAN_FFA1R MMIO32(CAN1_BASE + 0x214u)
#define CAN_FA1R MMIO32(CAN1_BASE + 0x21Cu)
#define CAN_F0R1 MMIO32(CAN1_BASE + 0x240u)
#define CAN_F0R2 MMIO32(CAN1_BASE + 0x244u)

#define MCR_INRQ (1u << 0)
#define MCR_SLEEP (1u << 1)
#define MCR_TXFP (1u << 2)
#define MCR_AWUM (1u << 5)
#define MCR_ABOM (1u << 6)
#define MSR_INAK (1u << 0)
#define TSR_TME_SHIFT 26
#define RF0R_FMP0 0x3u
#define RF0R_FOVR0 (1u << 4)
#define RF0R_RFOM0 (1u << 5)
#define MSR_ERRI (1u << 2)
#define IER_FMPIE0 (1u << 1)
#define IER_BOFIE (1u << 10)
#define IER_ERRIE (1u << 15)
#define ESR_BOFF (1u << 2)
#define TIR_TXRQ (1u << 0)
#define XIR_RTR (1u << 1)
#define XIR_IDE (1u << 2)
#define FMR_FINIT (1u << 0)

#define RCC_APB1ENR_CAN1EN (1u << 25)
#define CAN1_RX0_IRQN 20u
#define CAN1_SCE_IRQN 22u

#define BXCAN_POLLS 200000u /* bounded waits: a missing crystal or a bus without a peer never hangs the loop */
#define RX_RING 32u         /* power of two */

static port_can_frame_t rx_ring[RX_RING];
static volatile uint32_t rx_head, rx_tail, rx_overruns;
static bool can_up;
static uint32_t tx_lost;          /* frames not sent: bus-off, or no mailbox freed */
static volatile uint32_t bus_offs; /* entries into bus-off (the status-change interrupt) */

static void pin_af9(uint32_t port, uint32_t pin, bool pull_up)
{
    RCC_AHB1ENR |= 1u << port;
    (void)RCC_AHB1ENR; /* the clock enable takes effect before the next access */
    GPIO_MODER(port) = (GPIO_MODER(port) & ~(3u << (2u * pin))) | (2u << (2u * pin));
    GPIO_OSPEEDR(port) |= 3u << (2u * pin);
    GPIO_PUPDR(port) = (GPIO_PUPDR(port) & ~(3u << (2u * pin))) | ((pull_up ? 1u : 0u) << (2u * pin));
    uint32_t sh = 4u * (pin & 7u);
    GPIO_AFR(port, pin) = (GPIO_AFR(port, pin) & ~(0xFu << sh)) | (9u << sh);
}

/* The board's CAN1 pins: alternate function 9, RX pulled up (recessive when no transceiver drives it). */
static void pins_init(void)
{
    pin_af9(MFLC_CAN_TX_PORT, MFLC_CAN_TX_PIN, false);
    pin_af9(MFLC_CAN_RX_PORT, MFLC_CAN_RX_PIN, true);
}

static bool wait_msr(uint32_t bit, bool set)
{
    for (uint32_t i = 0; i < BXCAN_POLLS; i++) {
        if (((CAN_MSR & bit) != 0u) == set) {
            return true;
        }
    }
    return false;
}

/* Brings CAN1 up at MFLC_CAN_BITRATE; false if the clock gives no exact timing or the controller does not
 * leave initialisation (no bus: it waits for 11 recessive bits). */
static bool bxcan_init(void)
{
    bxcan_timing_t t;
    /* the exact 42 MHz APB1 of the crystal's PLL (port_stm32f405.c), never the HSI's */
    if ((RCC_CFGR & RCC_CFGR_SWS_MASK) != RCC_CFGR_SWS_PLL || (RCC_PLLCFGR & RCC_PLLCFGR_PLLSRC_HSE) == 0u ||
        bxcan_timing(42000000u, MFLC_CAN_BITRATE, 875u, &t) != 0) {
        return false;
    }
    pins_init();
    RCC_APB1ENR |= RCC_APB1ENR_CAN1EN;
    (void)RCC_APB1ENR;
    CAN_MCR = MCR_INRQ; /* leave sleep, request initialisation */
    if (!wait_msr(MSR_INAK, true)) {
        return false;
    }
    CAN_MCR = MCR_INRQ | MCR_TXFP | MCR_ABOM | MCR_AWUM;
    CAN_BTR = bxcan_btr(&t);
    /* filter bank 0: 32-bit mask mode, standard data frames whose identifier ends in this node */
    CAN_FMR |= FMR_FINIT;
    CAN_FA1R &= ~1u;
    CAN_FM1R &= ~1u;  /* mask mode */
    CAN_FS1R |= 1u;   /* 32-bit */
    CAN_FFA1R &= ~1u; /* FIFO 0 */
    CAN_F0R1 = (uint32_t)MFLC_CAN_NODE << 21;
    CAN_F0R2 = (7u << 21) | XIR_IDE | XIR_RTR;
    CAN_FA1R |= 1u;
    CAN_FMR &= ~FMR_FINIT;
    CAN_IER = IER_FMPIE0 | IER_ERRIE | IER_BOFIE;
    NVIC_IPR_BYTE(CAN1_RX0_IRQN) = 0x40;
    NVIC_ISER(CAN1_RX0_IRQN / 32u) = 1u << (CAN1_RX0_IRQN % 32u);
    NVIC_IPR_BYTE(CAN1_SCE_IRQN) = 0x40;
    NVIC_ISER(CAN1_SCE_IRQN / 32u) = 1u << (CAN1_SCE_IRQN % 32u);
    CAN_MCR &= ~MCR_INRQ;
    return wait_msr(MSR_INAK, false);
}

void CAN1_RX0_IRQHandler(void)
{
    while ((CAN_RF0R & RF0R_FMP0) != 0u) {
        uint32_t ir = CAN_RI0R, dt = CAN_RDT0R, lo = CAN_RDL0R, hi = CAN_RDH0R;
        CAN_RF0R = RF0R_RFOM0;
        if (rx_head - rx_tail >= RX_RING) {
            rx_overruns++;
            continue;
        }
        port_can_frame_t *f = &rx_ring[rx_head & (RX_RING - 1u)];
        f->flags = (uint8_t)(((ir & XIR_IDE) ? PORT_CAN_EXT : 0u) | ((ir & XIR_RTR) ? PORT_CAN_RTR : 0u));
        f->id = (ir & XIR_IDE) ? (ir >> 3) : (ir >> 21);
        f->len = (uint8_t)((dt & 0xFu) > 8u ? 8u : (dt & 0xFu));
        for (unsigned i = 0; i < 4u; i++) {
            f->data[i] = (uint8_t)(lo >> (8u * i));
            f->data[4u + i] = (uint8_t)(hi >> (8u * i));
        }
        rx_head++;
    }
    if (CAN_RF0R & RF0R_FOVR0) {
        rx_overruns++;
        CAN_RF0R = RF0R_FOVR0;
    }
}

/* Status change: with ERRIE and BOFIE set, ERRI rises when the controller enters bus-off (ABOM then brings it
 * back after 128 x 11 recessive bits, so polling ESR could miss a short one). */
void CAN1_SCE_IRQHandler(void)
{
    if (CAN_ESR & ESR_BOFF) {
        bus_offs++;
    }
    CAN_MSR = MSR_ERRI; /* rc_w1 */
}

uint8_t port_link_kind(void)
{
    return PORT_LINK_CAN;
}

bool port_can_recv(port_can_frame_t *f)
{
    static bool tried;
    if (!tried) {
        tried = true;
        can_up = bxcan_init();
    }
    if (rx_tail == rx_head) {
        return false;
    }
    *f = rx_ring[rx_tail & (RX_RING - 1u)];
    __asm__ volatile("" ::: "memory");
    rx_tail++;
    return true;
}

bool port_can_send(const port_can_frame_t *f)
{
    if (!can_up || f->len > 8u) {
        return false;
    }
    for (uint32_t i = 0; i < BXCAN_POLLS; i++) {
        uint32_t tsr = CAN_TSR;
        if (CAN_ESR & ESR_BOFF) {
            tx_lost++;
            return false; /* ABOM recovers after 128 x 11 recessive bits; this frame is lost */
        }
        for (unsigned m = 0; m < 3u; m++) {
            if (tsr & (1u << (TSR_TME_SHIFT + m))) {
                uint32_t lo = 0, hi = 0;
                for (unsigned k = 0; k < 4u; k++) {
                    lo |= (uint32_t)f->data[k] << (8u * k);
                    hi |= (uint32_t)f->data[4u + k] << (8u * k);
                }
                CAN_TDTR(m) = f->len;
                CAN_TDLR(m) = lo;
                CAN_TDHR(m) = hi;
                uint32_t id = (f->flags & PORT_CAN_EXT) ? ((f->id << 3) | XIR_IDE) : (f->id << 21);
                CAN_TIR(m) = id | ((f->flags & PORT_CAN_RTR) ? XIR_RTR : 0u) | TIR_TXRQ;
                return true;
            }
        }
    }
    tx_lost++;
    return false; /* no mailbox freed: nobody acknowledges on the bus */
}

uint8_t port_can_node(void)
{
    return MFLC_CAN_NODE;
}

void port_can_status(port_can_status_t *s)
{
    if (!can_up) {
        *s = (port_can_status_t){.state = PORT_CAN_STATE_BUS_OFF, .lost = tx_lost}; /* never joined the bus */
        return;
    }
    uint32_t esr = CAN_ESR;
    s->state = bxcan_esr_state(esr);
    s->tec = (uint8_t)(esr >> 16);
    s->rec = (uint8_t)(esr >> 24);
    s->bus_offs = bus_offs;
    s->lost = rx_overruns + tx_lost;
}
