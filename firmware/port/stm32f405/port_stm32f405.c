/* port_stm32f405.c - port.h on the STM32F405: clock, 100 Hz SysTick, watchdogs, reset record, LED, main().
 *
 * Clock: SYSCLK = HCLK = 168 MHz from the PLL (VCO input 1 MHz: M = input MHz, N 336, P 2, Q 7), fed by the
 * board's crystal (HSE) where it has one, else by the 16 MHz HSI. APB1 42 MHz, APB2 84 MHz, flash 5 wait
 * states. Every wait on a ready bit is bounded. A crystal that does not start falls back to the HSI (the same
 * 168 MHz, +-1 % instead of the crystal's ppm; reported as a warning). A PLL that does not lock is an error
 * state, never a wrong clock: the port stays on the HSI with the USART and SysTick set for 16 MHz, blinks the
 * LED fast and sends a TEXT every second; the application does not run. QEMU models no RCC (its registers
 * read 0, ready bits never set) but runs the core at 168 MHz: only a board file with `emulated = true`
 * (netduinoplus2) accepts a PLL that never locks, and only when RCC_CR reads back as absent.
 *
 * Watchdogs: the independent watchdog (IWDG, LSI clocked, ~1 s) is started first thing and fed by
 * port_watchdog_feed() from the main loop; the SysTick handler also resets the processor when the main loop
 * has not fed for 500 ms with interrupts on, recording where it was (the IWDG catches what that cannot:
 * interrupts off, a locked-up core). QEMU does not model the IWDG, so there only the SysTick path acts.
 * Reset record: fault and stall resets leave their cause and registers in .noinit RAM; the next boot reads it
 * together with RCC_CSR's reset flags and reports it (port_boot_report). See firmware/port/README.md.
 */
#include "port.h"

#include <string.h>

#include "frame.h"
#include "mflc_msgs.h"
#include "port_internal.h"
#include "semihost.h"
#include "stm32f405_regs.h"

_Static_assert((int)PORT_RESET_STALL == (int)MFLC_RESET_CAUSE_STALL && (int)PORT_RESET_FAULT == (int)MFLC_RESET_CAUSE_FAULT &&
                   (int)PORT_RESET_WATCHDOG == (int)MFLC_RESET_CAUSE_WATCHDOG &&
                   (int)PORT_RESET_LOW_POWER == (int)MFLC_RESET_CAUSE_LOW_POWER,
               "port.h reset causes must equal the schema's enum reset_cause");

#define HCLK_HZ 168000000u
#define HSI_HZ 16000000u
#define TICK_HZ 100u
#define CYCLES_PER_MS (HCLK_HZ / 1000u)
/* Bounded waits, in polls of the ready bit (a poll is a few cycles at 16 MHz). Crystals start in 1-10 ms
 * (HSE: up to ~130 ms), the PLL locks in ~0.1 ms (up to ~25 ms), the switch takes a few cycles. */
#define HSE_POLLS 500000u
#define PLL_POLLS 100000u
#define SWITCH_POLLS 20000u
/* The main loop not fed for this many 10 ms ticks with SysTick running: reset (well below the IWDG). */
#define STALL_TICKS 50u
/* IWDG: LSI ~32 kHz / 64 = 500 Hz, 500 counts: ~1 s (0.68-1.9 s over the LSI's 17-47 kHz). */
#define IWDG_PRESCALER 4u /* /64 */
#define IWDG_RELOAD 500u

/* ---- state ---- */
static volatile uint32_t ticks;  /* SysTick periods since port_init() */
static uint32_t ticks_consumed;  /* periods already reported by port_tick_due() */
static volatile uint32_t fed_at; /* ticks at the last port_watchdog_feed() */
static uint32_t systick_reload;
static uint8_t clock_status;     /* CLOCK_* */
static bool hse_failed;          /* the board's crystal did not start: the PLL runs from the HSI */
enum { CLOCK_PLL = 0, CLOCK_EMULATED = 1, CLOCK_PLL_FAILED = 2 };

/* ---- reset record in RAM that start-up does not clear ---- */
#define RECORD_MAGIC 0x6D666C63u /* "mflc" */
#define BOOTS_MAGIC 0x626F6F74u  /* "boot" */
typedef struct {
    uint32_t boots_magic;   /* BOOTS_MAGIC: boots is valid */
    uint32_t boots;         /* boots since power-on */
    uint32_t magic;         /* RECORD_MAGIC: the fields below describe the reset that just happened */
    uint32_t cause;         /* PORT_RESET_FAULT or PORT_RESET_STALL */
    uint32_t pc, lr, xpsr, cfsr, hfsr, bfar, exc;
    uint32_t check;         /* ~(xor of the fields above from magic on) */
} reset_record_t;
static reset_record_t g_record __attribute__((section(".noinit")));

/* What this boot found (filled by reset_init). */
static struct {
    uint8_t cause;
    uint32_t csr, boots;
    uint32_t pc, lr, cfsr, hfsr, bfar, exc;
} g_boot;

static uint32_t record_check(const reset_record_t *r)
{
    return ~(r->magic ^ r->cause ^ r->pc ^ r->lr ^ r->xpsr ^ r->cfsr ^ r->hfsr ^ r->bfar ^ r->exc);
}

void port_reset_now(uint32_t cause, const uint32_t *frame)
{
    __asm__ volatile("cpsid i" ::: "memory");
    uint32_t ipsr;
    __asm__ volatile("mrs %0, ipsr" : "=r"(ipsr));
    reset_record_t *r = &g_record;
    r->cause = cause;
    r->pc = frame[6];
    r->lr = frame[5];
    r->xpsr = frame[7];
    r->cfsr = SCB_CFSR;
    r->hfsr = SCB_HFSR;
    r->bfar = SCB_BFAR;
    r->exc = ipsr & 0x1FFu;
    r->magic = RECORD_MAGIC;
    r->check = record_check(r);
    __asm__ volatile("dsb" ::: "memory");
    SCB_AIRCR = SCB_AIRCR_VECTKEY | SCB_AIRCR_SYSRESETREQ;
    __asm__ volatile("dsb" ::: "memory");
    for (;;) {
    }
}

/* Reads and clears the reset flags and the record: the cause of this boot. */
static void reset_init(void)
{
    uint32_t csr = RCC_CSR;
    RCC_CSR |= RCC_CSR_RMVF;
    reset_record_t *r = &g_record;
    bool power_on = (csr & (RCC_CSR_PORRSTF | RCC_CSR_BORRSTF)) != 0u;
    if (r->boots_magic != BOOTS_MAGIC || power_on) {
        r->boots_magic = BOOTS_MAGIC;
        r->boots = 0;
    } else {
        r->boots++;
    }
    memset(&g_boot, 0, sizeof g_boot);
    g_boot.csr = csr;
    g_boot.boots = r->boots;
    if (r->magic == RECORD_MAGIC && r->check == record_check(r) &&
        (r->cause == PORT_RESET_FAULT || r->cause == PORT_RESET_STALL)) {
        g_boot.cause = (uint8_t)r->cause;
        g_boot.pc = r->pc;
        g_boot.lr = r->lr;
        g_boot.cfsr = r->cfsr;
        g_boot.hfsr = r->hfsr;
        g_boot.bfar = r->bfar;
        g_boot.exc = r->exc;
    } else if (csr & RCC_CSR_IWDGRSTF) {
        g_boot.cause = PORT_RESET_WATCHDOG;
    } else if (csr & RCC_CSR_LPWRRSTF) {
        g_boot.cause = PORT_RESET_LOW_POWER;
    } else if (csr & RCC_CSR_PORRSTF) {
        g_boot.cause = PORT_RESET_POWER_ON;
    } else if (csr & RCC_CSR_BORRSTF) {
        g_boot.cause = PORT_RESET_BROWNOUT;
    } else if (csr & RCC_CSR_SFTRSTF) {
        g_boot.cause = PORT_RESET_SOFTWARE;
    } else if (csr & RCC_CSR_PINRSTF) {
        g_boot.cause = PORT_RESET_PIN;
    } else {
        g_boot.cause = PORT_RESET_UNKNOWN;
    }
    r->magic = 0; /* consumed: a later reset without a record is not mistaken for this one */
}

uint8_t port_reset_cause(void)
{
    return g_boot.cause;
}

/* ---- text helpers (no printf in the image) ---- */
typedef struct {
    char *p;
    size_t n, cap;
} text_t;

static void put_s(text_t *t, const char *s)
{
    while (*s && t->n + 1u < t->cap) {
        t->p[t->n++] = *s++;
    }
    t->p[t->n] = 0;
}

static void put_hex(text_t *t, const char *label, uint32_t v)
{
    static const char digits[] = "0123456789abcdef";
    char b[9];
    for (int i = 0; i < 8; i++) {
        b[i] = digits[(v >> (28 - 4 * i)) & 0xFu];
    }
    b[8] = 0;
    put_s(t, label);
    put_s(t, b);
}

static void put_u(text_t *t, const char *label, uint32_t v)
{
    char b[11];
    int i = 10;
    b[i] = 0;
    do {
        b[--i] = (char)('0' + v % 10u);
        v /= 10u;
    } while (v && i > 0);
    put_s(t, label);
    put_s(t, &b[i]);
}

bool port_boot_report(unsigned index, uint8_t *severity, uint16_t *code, char *text, size_t cap)
{
    if (cap == 0u) {
        return false;
    }
    text_t t = {text, 0, cap};
    text[0] = 0;
    if (index == 0u) {
        static const char *const names[] = {"reset cause unknown", "power-on", "reset pin", "software reset",
                                            "watchdog (IWDG)", "main loop stalled", "fault", "brown-out",
                                            "low-power reset"};
        uint8_t c = g_boot.cause;
        *code = MFLC_EVENT_RESET;
        *severity = (c == PORT_RESET_FAULT || c == PORT_RESET_STALL || c == PORT_RESET_WATCHDOG)
                        ? (uint8_t)MFLC_SEVERITY_CRITICAL
                        : (c == PORT_RESET_BROWNOUT ? (uint8_t)MFLC_SEVERITY_WARNING : (uint8_t)MFLC_SEVERITY_INFO);
        put_s(&t, c < sizeof names / sizeof names[0] ? names[c] : "reset");
        if (c == PORT_RESET_FAULT) {
            put_hex(&t, " pc=", g_boot.pc);
            put_hex(&t, " lr=", g_boot.lr);
            put_hex(&t, " cfsr=", g_boot.cfsr);
            put_hex(&t, " hfsr=", g_boot.hfsr);
            if (g_boot.exc != 3u) {
                put_u(&t, " exc=", g_boot.exc); /* not a HardFault: which exception nobody handled */
            }
        } else if (c == PORT_RESET_STALL) {
            put_hex(&t, " pc=", g_boot.pc);
            put_hex(&t, " lr=", g_boot.lr);
        }
        put_u(&t, " #", g_boot.boots); /* boots since power-on */
        return true;
    }
    if (index == 1u && hse_failed) {
        *code = MFLC_EVENT_CLOCK;
        *severity = MFLC_SEVERITY_WARNING;
        put_u(&t, "clock: crystal (", MFLC_BOARD_HSE_HZ / 1000000u);
        put_s(&t, " MHz) did not start, PLL on the HSI (+-1 %)");
        return true;
    }
    return false;
}

/* ---- clock ---- */

/* PLL from `in_mhz` MHz: M = in_mhz (1 MHz VCO input), N 336 (336 MHz VCO), P 2 (168 MHz), Q 7 (48 MHz). */
static bool pll_start(uint32_t src, uint32_t in_mhz)
{
    RCC_PLLCFGR = (RCC_PLLCFGR & ~RCC_PLLCFGR_FIELDS) | (in_mhz << RCC_PLLCFGR_PLLM_SHIFT) |
                  (336u << RCC_PLLCFGR_PLLN_SHIFT) | (0u << RCC_PLLCFGR_PLLP_SHIFT) | src |
                  (7u << RCC_PLLCFGR_PLLQ_SHIFT);
    RCC_CR |= RCC_CR_PLLON;
    for (uint32_t i = 0; i < PLL_POLLS; i++) {
        if (RCC_CR & RCC_CR_PLLRDY) {
            return true;
        }
    }
    return false;
}

static void clock_init(void)
{
    /* buses first (valid at 16 MHz and at 168 MHz): AHB /1, APB1 /4, APB2 /2 */
    RCC_CFGR = (RCC_CFGR & ~RCC_CFGR_BUS_MASK) | (0u << RCC_CFGR_HPRE_SHIFT) | (5u << RCC_CFGR_PPRE1_SHIFT) |
               (4u << RCC_CFGR_PPRE2_SHIFT);
    RCC_CR |= RCC_CR_HSION;
    bool locked;
#if MFLC_BOARD_HSE_HZ
    RCC_CR |= RCC_CR_HSEON;
    bool hse = false;
    for (uint32_t i = 0; i < HSE_POLLS; i++) {
        if (RCC_CR & RCC_CR_HSERDY) {
            hse = true;
            break;
        }
    }
    if (hse) {
        locked = pll_start(RCC_PLLCFGR_PLLSRC_HSE, MFLC_BOARD_HSE_HZ / 1000000u);
    } else {
        RCC_CR &= ~RCC_CR_HSEON;
        hse_failed = true;
        locked = pll_start(0u, HSI_HZ / 1000000u);
    }
#else
    locked = pll_start(0u, HSI_HZ / 1000000u);
#endif
    if (!locked) {
#if MFLC_BOARD_EMULATED
        /* an emulator without RCC: the bit just set reads back 0 (on silicon HSION reads 1) */
        if ((RCC_CR & RCC_CR_HSION) == 0u) {
            clock_status = CLOCK_EMULATED;
            return;
        }
#endif
        RCC_CR &= ~RCC_CR_PLLON;
        clock_status = CLOCK_PLL_FAILED;
        return;
    }
    /* 5 wait states at 168 MHz and 2.7-3.6 V (RM0090 table 10), before raising the clock */
    FLASH_ACR = (FLASH_ACR & ~FLASH_ACR_LATENCY_MASK) | 5u | FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN;
    (void)FLASH_ACR;
    RCC_CFGR = (RCC_CFGR & ~RCC_CFGR_SW_MASK) | RCC_CFGR_SW_PLL;
    for (uint32_t i = 0; i < SWITCH_POLLS; i++) {
        if ((RCC_CFGR & RCC_CFGR_SWS_MASK) == RCC_CFGR_SWS_PLL) {
            return;
        }
    }
    /* the switch did not happen: the core is still on the HSI */
    clock_status = CLOCK_PLL_FAILED;
}

static bool clock_ok(void)
{
    return clock_status != CLOCK_PLL_FAILED;
}

/* ---- LED: slow heartbeat while running, a double blink after a fault/stall/watchdog reset, fast blinking
 * in the clock-error state ---- */
#ifdef MFLC_LED_PORT
static uint8_t led_pattern; /* 0 heartbeat, 1 double, 2 fast */

static void led_init(void)
{
    RCC_AHB1ENR |= 1u << MFLC_LED_PORT;
    (void)RCC_AHB1ENR;
    GPIO_MODER(MFLC_LED_PORT) = (GPIO_MODER(MFLC_LED_PORT) & ~(3u << (2u * MFLC_LED_PIN))) | (1u << (2u * MFLC_LED_PIN));
    uint8_t c = g_boot.cause;
    led_pattern = (c == PORT_RESET_FAULT || c == PORT_RESET_STALL || c == PORT_RESET_WATCHDOG) ? 1u : 0u;
}

static void led_tick(uint32_t t)
{
    uint32_t ph = t % 100u; /* ticks of the current second */
    bool on = led_pattern == 2u ? (ph % 25u) < 12u
                                : (ph < 5u || (led_pattern == 1u && ph >= 20u && ph < 25u));
    uint32_t bit = 1u << MFLC_LED_PIN;
    GPIO_BSRR(MFLC_LED_PORT) = (on == (MFLC_LED_ACTIVE_HIGH != 0)) ? bit : bit << 16;
}
#else
#define led_init() ((void)0)
#define led_tick(t) ((void)(t))
#endif

/* ---- SysTick: the 100 Hz timer, the stall detector and the LED ---- */
__attribute__((used)) void systick_isr(uint32_t *frame); /* used: only the asm below calls it */

/* Hands the stacked frame of what was interrupted to systick_isr (for the stall record). */
__attribute__((naked)) void SysTick_Handler(void)
{
    __asm__ volatile(
        "tst lr, #4\n"
        "ite eq\n"
        "mrseq r0, msp\n"
        "mrsne r0, psp\n"
        "b systick_isr\n");
}

void systick_isr(uint32_t *frame)
{
    uint32_t t = ticks + 1u;
    ticks = t;
    port_wake = 1;
    if (t - fed_at >= STALL_TICKS) {
        port_reset_now(PORT_RESET_STALL, frame);
    }
    led_tick(t);
}

static void systick_init(uint32_t hclk)
{
    systick_reload = hclk / TICK_HZ - 1u; /* 1,679,999 at 168 MHz: fits the 24-bit counter */
    SYST_CSR = 0;
    SYST_RVR = systick_reload;
    SYST_CVR = 0;
    SCB_SHPR3 = (SCB_SHPR3 & 0x00FFFFFFu) | (0x80u << 24);
    SYST_CSR = SYST_CSR_CLKSOURCE | SYST_CSR_TICKINT | SYST_CSR_ENABLE;
}

/* ---- watchdog ---- */
static void iwdg_start(void)
{
    IWDG_KR = IWDG_KEY_START; /* also starts the LSI */
    IWDG_KR = IWDG_KEY_UNLOCK;
    IWDG_PR = IWDG_PRESCALER;
    IWDG_RLR = IWDG_RELOAD;
    for (uint32_t i = 0; i < 100000u && (IWDG_SR & 3u) != 0u; i++) {
        /* the new prescaler and reload reach the LSI domain in a few LSI cycles (bounded: QEMU reads 0) */
    }
    IWDG_KR = IWDG_KEY_FEED;
}

void port_watchdog_feed(void)
{
    uint32_t t = ticks;
    if (t != fed_at) { /* at most once per tick: the register write costs more than the check */
        fed_at = t;
        IWDG_KR = IWDG_KEY_FEED;
    }
}

/* ---- port.h ---- */

void port_init(void)
{
    __asm__ volatile("cpsid i" ::: "memory");
    reset_init();
    iwdg_start();
    clock_init();
    ticks = 0;
    ticks_consumed = 0;
    fed_at = 0;
    led_init();
    uint32_t hclk = clock_ok() ? HCLK_HZ : HSI_HZ;
    link_init(MFLC_LINK_APB == 2 ? hclk / 2u : hclk / 4u);
    systick_init(hclk);
    __asm__ volatile("cpsie i" ::: "memory");
}

bool port_tick_due(void)
{
    if (ticks_consumed != ticks) {
        ticks_consumed++;
        return true;
    }
    return false;
}

uint32_t port_millis(void)
{
    uint32_t t, v;
    do {
        t = ticks;
        v = SYST_CVR;
    } while (t != ticks); /* retry if the tick interrupt ran in between */
    /* The counter runs down from the reload: elapsed cycles in this period = reload - VAL. */
    return t * (1000u / TICK_HZ) + (systick_reload - v) / CYCLES_PER_MS;
}

/* noinline: with LTO it would vanish into the main loop, and bench/insn_per_tick.py accounts by symbol */
#if MFLC_LINK_SEMIHOST
void link_semihost_wait(void); /* link_semihost.c */
#endif

__attribute__((noinline)) void port_idle(void)
{
#if MFLC_LINK_SEMIHOST
    /* the QEMU test image: the wait for input is the host's SYS_READ (a SysTick period that came first wins) */
    if (port_wake) {
        port_wake = 0;
        return;
    }
    link_semihost_wait();
    port_wake = 0;
    return;
#endif
    /* Interrupts off, check, WFI (wakes on a pending interrupt even while masked), interrupts on (the
     * interrupt runs), check again: nothing can slip in between a check and the sleep, and the bytes of a
     * frame before its delimiter cost an interrupt each, not a pass of the main loop. */
    for (;;) {
        __asm__ volatile("cpsid i" ::: "memory");
        if (port_wake) {
            port_wake = 0;
            __asm__ volatile("cpsie i" ::: "memory");
            return;
        }
        /* a pending interrupt is taken right after cpsie; if not yet, the next check misses its wake-up and
         * WFI returns at once (the interrupt is pending): one more turn, never a lost wake-up */
        __asm__ volatile("wfi\n cpsie i" ::: "memory");
    }
}

uint8_t port_board(void)
{
    return PORT_BOARD_STM32F405;
}

void port_exit(int code)
{
    link_flush();
    semihost_exit(code);
    /* No host (a board without debugger): stop here, interrupts off; the IWDG restarts the board. */
    __asm__ volatile("cpsid i" ::: "memory");
    for (;;)
        __asm__ volatile("wfi");
}

/* ---- the clock-error state ---- */

/* Sends a TEXT frame by polling (the link's interrupt and DMA paths are not trusted here). */
static void error_text(uint8_t severity, uint16_t code, const char *text)
{
    static mflc_msg_t msg;
    static uint8_t frame[96];
    memset(&msg, 0, sizeof msg);
    msg.id = MFLC_MSG_TEXT;
    msg.u.text.severity = severity;
    msg.u.text.code = code;
    size_t n = 0;
    while (n < sizeof msg.u.text.text && text[n] != 0) {
        n++;
    }
    memcpy(msg.u.text.text, text, n);
    msg.u.text.text_len = (uint16_t)n;
    int len = mflc_frame_encode(&msg, frame + 1, sizeof frame - 1u);
    if (len > 0) {
        frame[0] = 0; /* a leading delimiter ends whatever the line held */
        link_write_polled(frame, (size_t)len + 1u);
    }
}

/* PLL not locked: the image runs on the HSI with its timers set for it, tells why every second, never
 * starts the application. The watchdog is fed: rebooting would not fix a crystal or a PLL. */
static __attribute__((noreturn)) void clock_error_loop(void)
{
#ifdef MFLC_LED_PORT
    led_pattern = 2u;
#endif
    char text[64];
    uint8_t sev;
    uint16_t code;
    if (port_boot_report(0, &sev, &code, text, sizeof text)) {
        error_text(sev, code, text);
    }
    text_t t = {text, 0, sizeof text};
    put_s(&t, "clock error: PLL did not lock on the ");
    put_s(&t, MFLC_BOARD_HSE_HZ && !hse_failed ? "crystal" : "HSI");
    put_s(&t, hse_failed ? " (crystal failed too)" : "");
    put_s(&t, "; control stopped");
    uint32_t next = 0;
    for (;;) {
        port_watchdog_feed();
        if (ticks >= next) {
            next = ticks + TICK_HZ;
            error_text(MFLC_SEVERITY_CRITICAL, MFLC_EVENT_CLOCK, text);
        }
        __asm__ volatile("wfi");
    }
}

/* main() of the image: the application owns the loop (app_run() is declared by firmware/app/app.h). */
void app_run(void);

int main(void)
{
    port_init();
    if (!clock_ok()) {
        clock_error_loop();
    }
    app_run();
    port_exit(0);
    return 0;
}
