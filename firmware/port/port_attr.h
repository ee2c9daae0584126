/* port_attr.h - port-neutral placement and compiler attributes for the core and the application.
 *
 * MFLC_CCM marks a large object (Q tables, buffers) for the STM32F405's 64 KB core-coupled RAM at
 * 0x10000000 (CPU-only, not DMA: fine for tables the control loop reads). QEMU 7.2 has no CCM, so the
 * universal image (the default) links these objects into the 128 KB SRAM; a board-only build with
 * -DMFLC_STM32_CCM=ON puts them in CCM, for 192 KB in all. Objects keep C semantics: initialisers are
 * honoured (copied from flash at boot; zero-initialised objects cost their size in flash too).
 * On POSIX the macro is empty.
 */
#ifndef MFLC_PORT_ATTR_H
#define MFLC_PORT_ATTR_H

#if defined(MFLC_PORT_STM32F405)
#define MFLC_CCM __attribute__((section(".ccmram")))
#else
#define MFLC_CCM
#endif

#endif /* MFLC_PORT_ATTR_H */
