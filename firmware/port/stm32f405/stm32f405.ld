/* stm32f405.ld - memory map of the STM32F405xG (RM0090 2.3, 2.4): 1 MB flash, 128 KB SRAM, 64 KB CCM.
 *
 * .ccmram (MFLC_CCM in port_attr.h) is CPU-only RAM for big tables; it is loaded like .data (copied
 * from flash at boot). The main stack sits at the top of SRAM; _stack_size is reserved so that the
 * link fails instead of the stack silently overlapping .bss.
 */
ENTRY(Reset_Handler)

MEMORY
{
    FLASH (rx)  : ORIGIN = 0x08000000, LENGTH = 1024K
    SRAM  (rwx) : ORIGIN = 0x20000000, LENGTH = 128K
    CCM   (rw)  : ORIGIN = 0x10000000, LENGTH = 64K
}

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

    .ccmram :
    {
        . = ALIGN(4);
        _sccm = .;
        *(.ccmram .ccmram.*)
        . = ALIGN(4);
        _eccm = .;
    } > CCM AT > FLASH
    _siccm = LOADADDR(.ccmram);

    /* reservation only: the stack grows down from _estack into this */
    .stack (NOLOAD) :
    {
        . = ALIGN(8);
        . = . + _stack_size;
    } > SRAM
    ASSERT(ADDR(.stack) + SIZEOF(.stack) <= _estack, "stack reservation does not fit in SRAM")
}
