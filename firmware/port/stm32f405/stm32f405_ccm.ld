/* stm32f405_ccm.ld - board-only image: MFLC_CCM objects in the 64 KB core-coupled RAM at 0x10000000
 * (192 KB usable in all). Such an image bus-faults at boot in QEMU 7.2, which has no CCM.
 */
INCLUDE stm32f405_memory.ld
REGION_ALIAS("TABLE_RAM", CCM);
INCLUDE stm32f405_sections.ld
