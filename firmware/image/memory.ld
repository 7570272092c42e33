/*
 * QEMU's `virt` board: RAM from 0x4000_0000 (the device tree sits at its start); the image is
 * loaded at 0x4008_0000, the Linux image offset. 8 MiB hold the code, the half-megabyte model
 * and the stacks; the board is started with 128 MiB.
 */
MEMORY
{
	image : ORIGIN = 0x40080000, LENGTH = 8M
}
