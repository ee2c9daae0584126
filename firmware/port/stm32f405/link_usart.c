/* link_usart.c - the host link on the board's USART (mflc_board.h): rings, interrupts or DMA, line errors.
 *
 * Receive: a 1 KB ring. With DMA (MFLC_LINK_DMA, real boards) the USART's RX DMA stream fills it in
 * circular mode and the CPU runs no code per byte; the main loop is woken by the idle-line interrupt (once
 * per burst: one frame, or the frames of one host write) and by the half/full-ring interrupts. Without DMA
 * (QEMU, which models neither DMA nor the idle flag) the RXNE interrupt stores each byte and wakes the
 * main loop only at a frame delimiter (0x00; an SLCAN image: the end of a line, port_link_wake_byte) or at a
 * half-full ring.
 * Transmit: a 1 KB ring that port_link_write() fills and returns; DMA sends contiguous runs of it (one
 * interrupt per run), or the TXE interrupt a byte at a time. QEMU's USART model never raises the TXE
 * interrupt (its transmission is synchronous, TXE always set), so the interrupt path also pends the
 * USART interrupt in the NVIC itself; on a board that only adds one early entry of the same handler.
 * Errors: overruns (ORE, or a full receive ring) and framing/noise errors (FE, NE) are counted.
 */
#include <string.h>

#include "port_internal.h"
#include "stm32f405_regs.h"

#define LB MFLC_LINK_BASE
#define RX_RING 1024u
#define TX_RING 1024u
#define RX_MASK (RX_RING - 1u)
_Static_assert(RX_RING / 2u == 1u << 9, "the interrupt tests used >> 9 for a half-full ring");
#define TX_MASK (TX_RING - 1u)
_Static_assert((RX_RING & RX_MASK) == 0 && (TX_RING & TX_MASK) == 0, "rings must be powers of two");

/* Indices run free (uint32_t, wrapping) and are masked on use. rx: the producer is the ISR or the DMA, the
 * consumer the main loop; tx: the producer is the main loop, the consumer the ISR or the DMA. The state the
 * interrupt touches is one struct, so the handler addresses it from one base register. */
static struct {
    volatile uint32_t rx_head, rx_tail;
    volatile uint32_t tx_head, tx_tail;
    volatile uint32_t err_overrun, err_framing;
    volatile uint32_t tx_irq_on; /* interrupt path: TXEIE is set (the ring has bytes for the ISR) */
    _Alignas(4) uint8_t rx_ring[RX_RING];
    _Alignas(4) uint8_t tx_ring[TX_RING];
} L;
volatile uint8_t port_wake;

#define rx_head L.rx_head
#define rx_tail L.rx_tail
#define tx_head L.tx_head
#define tx_tail L.tx_tail
#define err_overrun L.err_overrun
#define err_framing L.err_framing
#define tx_irq_on L.tx_irq_on
#define rx_ring L.rx_ring
#define tx_ring L.tx_ring

#define BARRIER() __asm__ volatile("" ::: "memory")
#define IRQ_OFF() __asm__ volatile("cpsid i" ::: "memory")
#define IRQ_ON() __asm__ volatile("cpsie i" ::: "memory")

#if MFLC_LINK_DMA
#define DB MFLC_LINK_DMA_BASE
#define RXS MFLC_LINK_DMA_RX_STREAM
#define TXS MFLC_LINK_DMA_TX_STREAM
static uint32_t rx_base;            /* rx_head = rx_base + ring position; rx_base advances a ring per lap */
static uint32_t rx_last_pos;
static volatile uint32_t tx_dma_len; /* bytes of the DMA transfer in flight, 0: idle */
#endif

static void gpio_af(uint32_t port, uint32_t pin, bool pull_up)
{
    RCC_AHB1ENR |= 1u << port;
    (void)RCC_AHB1ENR; /* the clock enable takes effect before the next access */
    GPIO_MODER(port) = (GPIO_MODER(port) & ~(3u << (2u * pin))) | (2u << (2u * pin));
    GPIO_OSPEEDR(port) |= 3u << (2u * pin);
    GPIO_PUPDR(port) = (GPIO_PUPDR(port) & ~(3u << (2u * pin))) | ((pull_up ? 1u : 0u) << (2u * pin));
    uint32_t sh = 4u * (pin & 7u);
    GPIO_AFR(port, pin) = (GPIO_AFR(port, pin) & ~(0xFu << sh)) | (MFLC_LINK_AF << sh);
}

void link_init(uint32_t pclk_hz)
{
    rx_head = rx_tail = tx_head = tx_tail = 0;
    err_overrun = err_framing = 0;
    port_wake = 0;
#if MFLC_LINK_APB == 2
    RCC_APB2ENR |= 1u << MFLC_LINK_RCC_BIT;
    (void)RCC_APB2ENR;
#else
    RCC_APB1ENR |= 1u << MFLC_LINK_RCC_BIT;
    (void)RCC_APB1ENR;
#endif
    gpio_af(MFLC_LINK_TX_PORT, MFLC_LINK_TX_PIN, false);
    gpio_af(MFLC_LINK_RX_PORT, MFLC_LINK_RX_PIN, true);

    USART_CR1(LB) = 0;
    USART_CR2(LB) = 0; /* 1 stop bit */
    USART_CR3(LB) = 0; /* no flow control */
    /* Oversampling by 16: BRR = PCLK / baud (mantissa.fraction in 12.4), rounded. */
    USART_BRR(LB) = (pclk_hz + MFLC_LINK_BAUD / 2u) / MFLC_LINK_BAUD;
#if MFLC_LINK_DMA
    RCC_AHB1ENR |= 1u << MFLC_LINK_DMA_RCC_BIT;
    (void)RCC_AHB1ENR;
    rx_base = rx_last_pos = 0;
    tx_dma_len = 0;
    /* RX: peripheral to memory, circular over the whole ring, interrupts at half and full */
    DMA_SCR(DB, RXS) = 0;
    DMA_IFCR(DB, RXS) = DMA_FLAGS_ALL << DMA_FLAG_SHIFT(RXS);
    DMA_SPAR(DB, RXS) = (uint32_t)(uintptr_t)&USART_DR(LB);
    DMA_SM0AR(DB, RXS) = (uint32_t)(uintptr_t)rx_ring;
    DMA_SNDTR(DB, RXS) = RX_RING;
    DMA_SFCR(DB, RXS) = 0; /* direct mode */
    DMA_SCR(DB, RXS) = DMA_SCR_CHSEL(MFLC_LINK_DMA_RX_CHANNEL) | DMA_SCR_PL_HIGH | DMA_SCR_MINC | DMA_SCR_CIRC |
                       DMA_SCR_HTIE | DMA_SCR_TCIE | DMA_SCR_TEIE | DMA_SCR_EN;
    /* TX: memory to peripheral, one contiguous run of the ring per transfer */
    DMA_SCR(DB, TXS) = 0;
    DMA_IFCR(DB, TXS) = DMA_FLAGS_ALL << DMA_FLAG_SHIFT(TXS);
    DMA_SPAR(DB, TXS) = (uint32_t)(uintptr_t)&USART_DR(LB);
    DMA_SFCR(DB, TXS) = 0;
    USART_CR3(LB) = USART_CR3_DMAR | USART_CR3_DMAT | USART_CR3_EIE;
    USART_CR1(LB) = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_IDLEIE;
    NVIC_IPR_BYTE(MFLC_LINK_DMA_RX_IRQN) = 0x40;
    NVIC_IPR_BYTE(MFLC_LINK_DMA_TX_IRQN) = 0x40;
    NVIC_ISER(MFLC_LINK_DMA_RX_IRQN / 32u) = 1u << (MFLC_LINK_DMA_RX_IRQN % 32u);
    NVIC_ISER(MFLC_LINK_DMA_TX_IRQN / 32u) = 1u << (MFLC_LINK_DMA_TX_IRQN % 32u);
#else
    tx_irq_on = 0;
    USART_CR1(LB) = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
#endif
    NVIC_IPR_BYTE(MFLC_LINK_IRQN) = 0x40; /* above SysTick: a byte must not wait for the tick handler */
    NVIC_ISER(MFLC_LINK_IRQN / 32u) = 1u << (MFLC_LINK_IRQN % 32u);
}

void port_link_errors(uint32_t *overruns, uint32_t *framing)
{
    *overruns = err_overrun;
    *framing = err_framing;
}

/* ------------------------------------------------------------------------------------------ receive */

#if MFLC_LINK_DMA
/* Bytes the RX DMA has written since boot. Runs with interrupts off or in an interrupt of the link: the
 * half/full interrupts see every lap, so less than one lap passes between two calls. A ring overrun (the
 * main loop more than a ring behind) moves the tail forward and counts the lost bytes. */
static uint32_t rx_dma_head(void)
{
    uint32_t pos = (RX_RING - DMA_SNDTR(DB, RXS)) & RX_MASK;
    if (pos < rx_last_pos) {
        rx_base += RX_RING;
    }
    rx_last_pos = pos;
    uint32_t head = rx_base + pos;
    if (head - rx_tail > RX_RING) {
        err_overrun += head - rx_tail - RX_RING;
        rx_tail = head - RX_RING;
    }
    rx_head = head;
    return head;
}

void link_dma_rx_isr(void)
{
    uint32_t flags = (DMA_ISR(DB, RXS) >> DMA_FLAG_SHIFT(RXS)) & DMA_FLAGS_ALL;
    DMA_IFCR(DB, RXS) = flags << DMA_FLAG_SHIFT(RXS);
    (void)rx_dma_head();
    port_wake = 1;
}
#endif

size_t port_link_read(uint8_t *buf, size_t cap)
{
#if MFLC_LINK_DMA
    IRQ_OFF();
    uint32_t head = rx_dma_head();
    uint32_t tail = rx_tail;
    IRQ_ON();
#else
    uint32_t head = rx_head;
    uint32_t tail = rx_tail;
#endif
    BARRIER(); /* read the index before the bytes it covers */
    uint32_t n = head - tail;
    if (n > cap) {
        n = (uint32_t)cap;
    }
    uint32_t off = tail & RX_MASK;
    uint32_t first = RX_RING - off < n ? RX_RING - off : n;
    memcpy(buf, &rx_ring[off], first);
    if (n > first) {
        memcpy(buf + first, rx_ring, n - first);
    }
    BARRIER();
#if MFLC_LINK_DMA
    IRQ_OFF();
    if (rx_tail == tail) { /* unless an overrun moved it meanwhile */
        rx_tail = tail + n;
    }
    IRQ_ON();
#else
    rx_tail = tail + n;
#endif
    return n;
}

size_t port_link_peek(const uint8_t **data)
{
#if MFLC_LINK_DMA
    IRQ_OFF();
    uint32_t head = rx_dma_head();
    IRQ_ON();
#else
    uint32_t head = rx_head;
#endif
    BARRIER(); /* the index before the bytes it covers */
    uint32_t tail = rx_tail;
    uint32_t off = tail & RX_MASK;
    uint32_t n = head - tail;
    *data = &rx_ring[off];
    return RX_RING - off < n ? RX_RING - off : n; /* up to the end of the ring; the rest comes next call */
}

void port_link_consume(size_t n)
{
    BARRIER(); /* done with the bytes before releasing their room */
#if MFLC_LINK_DMA
    IRQ_OFF();
    rx_tail = rx_tail + (uint32_t)n; /* (an overrun may have moved it: then the bytes were lost anyway) */
    IRQ_ON();
#else
    rx_tail = rx_tail + (uint32_t)n;
#endif
}

/* ------------------------------------------------------------------------------------------ transmit */

#if MFLC_LINK_DMA
/* Starts the DMA on the next contiguous run of the ring if it is idle. Interrupts off or in its ISR. */
static void tx_dma_start(void)
{
    uint32_t t = tx_tail, h = tx_head;
    if (tx_dma_len != 0u || t == h) {
        return;
    }
    uint32_t off = t & TX_MASK;
    uint32_t n = h - t;
    if (n > TX_RING - off) {
        n = TX_RING - off;
    }
    DMA_IFCR(DB, TXS) = DMA_FLAGS_ALL << DMA_FLAG_SHIFT(TXS);
    DMA_SM0AR(DB, TXS) = (uint32_t)(uintptr_t)&tx_ring[off];
    DMA_SNDTR(DB, TXS) = n;
    tx_dma_len = n;
    DMA_SCR(DB, TXS) = DMA_SCR_CHSEL(MFLC_LINK_DMA_TX_CHANNEL) | DMA_SCR_PL_HIGH | DMA_SCR_MINC | DMA_SCR_DIR_M2P |
                       DMA_SCR_TCIE | DMA_SCR_TEIE | DMA_SCR_EN;
}

/* Transfer complete (the stream disabled itself): the run has left the ring; start the next one. */
void link_dma_tx_isr(void)
{
    uint32_t flags = (DMA_ISR(DB, TXS) >> DMA_FLAG_SHIFT(TXS)) & DMA_FLAGS_ALL;
    DMA_IFCR(DB, TXS) = flags << DMA_FLAG_SHIFT(TXS);
    if (flags & (DMA_FLAG_TC | DMA_FLAG_TE)) {
        tx_tail += tx_dma_len;
        tx_dma_len = 0;
        tx_dma_start();
    }
}

static void tx_kick(void)
{
    IRQ_OFF();
    tx_dma_start();
    IRQ_ON();
}
#else
/* Moves bytes from the ring to the USART while it takes them (in the USART interrupt; not inlined, so the
 * receive path of the handler needs no stack frame). */
static __attribute__((noinline)) void tx_pump(void)
{
    uint32_t t = tx_tail;
    uint32_t h = tx_head;
    while (t != h) {
        if (!(USART_SR(LB) & USART_SR_TXE)) {
            tx_tail = t;
            return; /* the TXE interrupt brings us back */
        }
        USART_DR(LB) = tx_ring[t & TX_MASK];
        t++;
    }
    tx_tail = t;
    tx_irq_on = 0;
    USART_CR1(LB) &= ~USART_CR1_TXEIE;
}

static void tx_kick(void)
{
    IRQ_OFF();
    if (!tx_irq_on) {
        tx_irq_on = 1;
        USART_CR1(LB) |= USART_CR1_TXEIE;
    }
    IRQ_ON();
    NVIC_ISPR(MFLC_LINK_IRQN / 32u) = 1u << (MFLC_LINK_IRQN % 32u); /* QEMU raises no TXE interrupt */
}
#endif

void port_link_write(const uint8_t *buf, size_t len)
{
    while (len > 0u) {
        uint32_t h = tx_head;
        uint32_t space = TX_RING - (h - tx_tail);
        if (space == 0u) {
            /* full: what is queued drains at line speed (89 ms for the whole ring at 115200 baud, 1.1 s at
             * 9600). Draining is progress: the watchdog is fed while bytes leave, so only a line that stops
             * moving (a dead USART or DMA) looks like a stalled main loop */
            uint32_t tail = tx_tail;
            tx_kick();
            __asm__ volatile("wfi");
            if (tx_tail != tail) {
                port_watchdog_feed();
            }
            continue;
        }
        uint32_t off = h & TX_MASK;
        uint32_t n = len < space ? (uint32_t)len : space;
        if (n > TX_RING - off) {
            n = TX_RING - off;
        }
        memcpy(&tx_ring[off], buf, n);
        BARRIER(); /* the bytes before the index that publishes them */
        tx_head = h + n;
        buf += n;
        len -= n;
    }
    tx_kick();
}

void link_flush(void)
{
    for (uint32_t i = 0; i < 2000000u && (tx_tail != tx_head || !(USART_SR(LB) & USART_SR_TC)); i++) {
        /* bounded: a full ring takes 89 ms at 115200 baud */
    }
}

void link_write_polled(const uint8_t *buf, size_t len)
{
    IRQ_OFF();
    USART_CR3(LB) &= ~USART_CR3_DMAT;
    USART_CR1(LB) &= ~USART_CR1_TXEIE;
    IRQ_ON();
    for (size_t i = 0; i < len; i++) {
        while (!(USART_SR(LB) & USART_SR_TXE)) {
        }
        USART_DR(LB) = buf[i];
    }
}

/* ------------------------------------------------------------------------------------------ interrupt */

#if !MFLC_LINK_DMA
/* A received byte with an error flag, or into a ring at least half full: count, store if there is room, and
 * wake the main loop. */
static __attribute__((noinline)) void rx_slow(uint32_t sr, uint32_t b)
{
    b &= 0xFFu;
    if (sr & USART_SR_ORE) {
        err_overrun++;
    } else if (sr & (USART_SR_FE | USART_SR_NE)) {
        err_framing++;
    }
    uint32_t head = rx_head;
    if (head - rx_tail < RX_RING) {
        rx_ring[head & RX_MASK] = (uint8_t)b;
        BARRIER();
        rx_head = head + 1u;
    } else {
        err_overrun++;
    }
    port_wake = 1;
}
#endif

void link_usart_isr(void)
{
    uint32_t sr = USART_SR(LB);
#if MFLC_LINK_DMA
    /* The DMA reads DR. IDLE, FE, NE and ORE clear with a read of SR then of DR: read DR here only while no
     * byte waits in it (RXNE clear), else the DMA's read of that byte clears them. */
    if (sr & (USART_SR_FE | USART_SR_NE)) {
        err_framing++;
    }
    if (sr & USART_SR_ORE) {
        err_overrun++;
    }
    if ((sr & (USART_SR_IDLE | USART_SR_FE | USART_SR_NE | USART_SR_ORE)) && !(sr & USART_SR_RXNE)) {
        (void)USART_DR(LB);
    }
    port_wake = 1;
#else
    /* RXNE (ORE, FE and NE come with it; the same SR-then-DR sequence clears them). The common case (a byte,
     * no error, the ring less than half full) is kept short: it runs once per received byte. */
    if (sr & USART_SR_RXNE) {
        uint32_t b = USART_DR(LB);
        uint32_t head = rx_head;
        uint32_t used = head - rx_tail;
        if (__builtin_expect(((sr & (USART_SR_FE | USART_SR_NE | USART_SR_ORE)) | (used >> 9)) != 0u, 0)) {
            rx_slow(sr, b);
        } else {
            rx_ring[head & RX_MASK] = (uint8_t)b;
            BARRIER(); /* store the byte before publishing the index */
            rx_head = head + 1u;
            if ((b & 0xFFu) == port_link_wake_byte) {
                port_wake = 1; /* a frame (or an SLCAN line) is complete: the main loop reads */
            }
        }
    }
    if (tx_irq_on) {
        tx_pump();
    }
#endif
}
