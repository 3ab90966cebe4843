"""The booted-box test: a Debian box in QEMU set up and tested as a gallery technician would."""
