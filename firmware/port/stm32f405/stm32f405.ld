/* stm32f405.ld - linker script of the universal image (real STM32F405 boards and QEMU netduinoplus2).
 *
 * MFLC_CCM objects go to SRAM here, because QEMU 7.2 has no CCM: the image then needs only memory that
 * exists on both (flash, 128 KB SRAM). For a board-only image that puts them in the 64 KB CCM, link with
 * stm32f405_ccm.ld instead (CMake: -DMFLC_STM32_CCM=ON). Needs -L<this directory> for INCLUDE.
 */
INCLUDE stm32f405_memory.ld
REGION_ALIAS("TABLE_RAM", SRAM);
INCLUDE stm32f405_sections.ld
