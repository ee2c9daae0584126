/* stm32f405_sections.ld - output sections of the STM32F405 image; TABLE_RAM is set by the including
 * script (stm32f405.ld: SRAM, stm32f405_ccm.ld: CCM).
 *
 * .ccmram holds MFLC_CCM objects (port_attr.h), loaded like .data (copied from flash at boot). The main
 * stack sits at the top of SRAM; _stack_size is reserved so that the link fails instead of the stack
 * silently overlapping .bss.
 */
ENTRY(Reset_Handler)

_stack_size = DEFINED(_stack_size) ? _stack_size : 8K;
_estack = ORIGIN(SRAM) + LENGTH(SRAM);

SECTIONS
{
    .isr_vector :
    {
        . = ALIGN(512);
        KEEP(*(.isr_vector))
    } > FLASH

    .text :
    {
        *(.text .text.*)
        *(.rodata .rodata.*)
        . = ALIGN(4);
    } > FLASH

    /* unwind tables only come from libgcc helpers; kept so the link never errors on them */
    .ARM.exidx :
    {
        *(.ARM.exidx* .gnu.linkonce.armexidx.*)
    } > FLASH

    .data :
    {
        . = ALIGN(4);
        _sdata = .;
        *(.data .data.*)
        . = ALIGN(4);
        _edata = .;
    } > SRAM AT > FLASH
    _sidata = LOADADDR(.data);

    .bss (NOLOAD) :
    {
        . = ALIGN(4);
        _sbss = .;
        *(.bss .bss.*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > SRAM

    /* not cleared by start-up: the reset record survives a reset (port_stm32f405.c) */
    .noinit (NOLOAD) :
    {
        . = ALIGN(4);
        *(.noinit .noinit.*)
        . = ALIGN(4);
    } > SRAM

    .ccmram :
    {
        . = ALIGN(4);
        _sccm = .;
        *(.ccmram .ccmram.*)
        . = ALIGN(4);
        _eccm = .;
    } > TABLE_RAM AT > FLASH
    _siccm = LOADADDR(.ccmram);

    /* reservation only: the stack grows down from _estack into this */
    .stack (NOLOAD) :
    {
        . = ALIGN(8);
        . = . + _stack_size;
    } > SRAM
    ASSERT(ADDR(.stack) + SIZEOF(.stack) <= _estack, "stack reservation does not fit in SRAM")
}
