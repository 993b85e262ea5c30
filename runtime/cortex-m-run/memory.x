/* qemu's mps2-an386 (Cortex-M4): 4 MiB SSRAM1 at 0 holds the image, 4 MiB SSRAM2/3 the data. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM : ORIGIN = 0x20000000, LENGTH = 4M
}
