/* qempc bare-metal images (Cortex-M4F / M7): code and constants in FLASH, .data copied to RAM at
 * reset, .bss zeroed, the stack at the top of RAM. The sizes are QEMU mps2-an386 / -an500's
 * (ZBT SSRAM at 0x0 and 0x20000000, 4 MB each); a real part has its own lengths, the section
 * sizes do not depend on them. */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   (rwx) : ORIGIN = 0x20000000, LENGTH = 4M
}
ENTRY(qempc_reset_handler)
SECTIONS
{
  .text : {
    KEEP(*(.vectors))
    *(.text*)
    . = ALIGN(4);
  } > FLASH
  .rodata : {
    *(.rodata*)
    . = ALIGN(4);
  } > FLASH
  .ARM.exidx : { *(.ARM.exidx*) } > FLASH
  .data : {
    __data_start = .;
    *(.data*)
    . = ALIGN(4);
    __data_end = .;
  } > RAM AT > FLASH
  __data_load = LOADADDR(.data);
  .bss (NOLOAD) : {
    __bss_start = .;
    *(.bss*)
    *(COMMON)
    . = ALIGN(4);
    __bss_end = .;
  } > RAM
  end = .;
  _end = .;
  __stack_top = ORIGIN(RAM) + LENGTH(RAM);
}
