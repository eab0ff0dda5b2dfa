"""Hardware-in-the-loop: the vcan suite natively or in a QEMU guest with real SocketCAN."""
