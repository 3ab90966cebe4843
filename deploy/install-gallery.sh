# shellcheck shell=bash
# The installation options of install.sh: the screen's kernel parameters, the BlueZ settings Wii
# Remotes need, and the optional read-only root (docs/installing.md, sections 2, 4 and 9).
# Sourced by install.sh once run() exists: every change goes through run, so --dry-run shows it.
# Uses install.sh's PREFIX, CONFIG_DIR, STATE_DIR, DRY_RUN, APT. Entry point:
#     gallery_setup READ_ONLY_ROOT DATA_DEVICE
# READ_ONLY_ROOT: "" leaves it as it is, 1 turns it on, 0 off; DATA_DEVICE: a partition to mount
# on STATE_DIR, or "".

boot_cmdline_file() {
    local f
    for f in /boot/firmware/cmdline.txt /boot/cmdline.txt; do
        if [ -f "$f" ]; then
            echo "$f"
            return
        fi
    done
}

# consoleblank=0, video=CONNECTOR:MODE from [display], overlayroot=... with --read-only-root.
configure_kernel_cmdline() {
    local cmdline flag=()
    cmdline=$(boot_cmdline_file)
    case "$READ_ONLY_ROOT" in
        1) flag=(--read-only-root) ;;
        0) flag=(--writable-root) ;;
    esac
    if [ -z "$cmdline" ]; then
        echo "note: no /boot/firmware/cmdline.txt (not Raspberry Pi OS?): add consoleblank=0 and, for a"
        echo "      fixed HDMI mode, video=HDMI-A-1:1280x720@60D to the kernel command line yourself."
        return
    fi
    run "$PREFIX/bin/python" -m appliance.bootcmd --config "$CONFIG_DIR/config.toml" --cmdline "$cmdline" "${flag[@]}"
}

# ClassicBondedOnly=false and fast reconnection, the service user in group bluetooth (BlueZ's
# D-Bus policy) so it may reconnect remotes, and the radio unblocked.
configure_bluetooth() {
    run "$PREFIX/bin/python" -m appliance.bluetooth configure-bluez --folder /etc/bluetooth
    if getent group bluetooth >/dev/null; then
        run usermod -aG bluetooth dancebox
    fi
    if command -v rfkill >/dev/null; then
        run rfkill unblock bluetooth
    fi
    if grep -qs -- "noplugin=.*wiimote" /lib/systemd/system/bluetooth.service /etc/systemd/system/bluetooth.service.d/*.conf; then
        echo "warning: bluetoothd runs with the wiimote plugin disabled (--noplugin): Wii Remotes will not pair" >&2
    fi
    if systemctl list-unit-files bluetooth.service >/dev/null 2>&1; then
        run systemctl restart bluetooth.service
    fi
}

# The data partition on STATE_DIR (by UUID in fstab), so it stays writable under the overlay.
mount_data_partition() {
    local uuid
    if [ -n "$DATA_DEVICE" ]; then
        uuid=$(blkid -s UUID -o value "$DATA_DEVICE" 2>/dev/null || true)
        if [ -z "$uuid" ] && [ "$DRY_RUN" = 0 ]; then
            echo "install.sh: $DATA_DEVICE has no file system: make one first (sudo mkfs.ext4 -L dancebox $DATA_DEVICE)" >&2
            exit 1
        fi
        if ! grep -qs " $STATE_DIR " /etc/fstab; then
            run sh -c "echo 'UUID=${uuid:-<uuid of $DATA_DEVICE>} $STATE_DIR ext4 defaults,noatime,commit=5 0 2' >> /etc/fstab"
        fi
        if ! mountpoint -q "$STATE_DIR"; then
            run mount "$STATE_DIR"
            run systemd-tmpfiles --create /etc/tmpfiles.d/dancebox.conf
        fi
    fi
    if ! mountpoint -q "$STATE_DIR"; then
        echo "install.sh: --read-only-root needs $STATE_DIR on a partition of its own, or songs would live in RAM." >&2
        echo "  Make one (docs/installing.md, 9) and give it: --data-device=/dev/mmcblk0p3" >&2
        if [ "$DRY_RUN" = 0 ]; then
            exit 1
        fi
    fi
}

# overlayroot=tmpfs:recurse=0: / read-only under a RAM overlay, STATE_DIR (its own mount) writable.
configure_read_only_root() {
    if [ "$READ_ONLY_ROOT" != 1 ]; then
        return
    fi
    mount_data_partition
    if [ "$APT" = 1 ]; then
        run env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends overlayroot initramfs-tools
    fi
    # Raspberry Pi OS boots an initramfs only when config.txt says so (bookworm: auto_initramfs=1).
    if [ -f /boot/firmware/config.txt ] && ! grep -qs "^auto_initramfs=1" /boot/firmware/config.txt; then
        run sh -c "echo auto_initramfs=1 >> /boot/firmware/config.txt"
    fi
    run update-initramfs -u
}

gallery_setup() {
    READ_ONLY_ROOT=$1
    DATA_DEVICE=$2
    configure_bluetooth
    configure_read_only_root
    configure_kernel_cmdline
    if [ "$READ_ONLY_ROOT" = 1 ]; then
        echo "Read-only root: reboot to take it into use; 'dancebox ctl status' shows storage.active."
    elif [ "$READ_ONLY_ROOT" = 0 ]; then
        echo "Writable root again after the next reboot."
    fi
}
