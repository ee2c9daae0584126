/* stm32f405_memory.ld - STM32F405xG memory (RM0090 2.3, 2.4): 1 MB flash, 128 KB SRAM, 64 KB CCM.
 * QEMU 7.2's netduinoplus2 differs: no CCM at 0x10000000 (an access is a bus fault) and 192 KB of SRAM
 * at 0x20000000. Only flash and the first 128 KB of SRAM exist on both.
 */
MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
    SRAM  (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
    CCM   (rw)  : ORIGIN = 0x10000000, LENGTH = 64K
}
