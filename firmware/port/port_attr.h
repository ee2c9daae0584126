/* port_attr.h - port-neutral placement and compiler attributes for the core and the application.
 *
 * MFLC_CCM puts a large object (Q tables, buffers) into the STM32F405's 64 KB core-coupled RAM at
 * 0x10000000 instead of the 128 KB main SRAM. CCM is reachable only by the CPU (not by DMA), which is
 * fine for tables the control loop reads. Objects keep C semantics: initialisers are honoured (copied
 * from flash at boot, zero-initialised objects cost their size in flash too). On POSIX it is empty.
 */
#ifndef MFLC_PORT_ATTR_H
#define MFLC_PORT_ATTR_H

#if defined(MFLC_PORT_STM32F405)
#define MFLC_CCM __attribute__((section(".ccmram")))
#else
#define MFLC_CCM
#endif

#endif /* MFLC_PORT_ATTR_H */
