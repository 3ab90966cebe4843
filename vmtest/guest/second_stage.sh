#!/bin/bash
# The first process of the arm64 build guest (vmtest/build_image_arm64.sh): finish the root that
# debootstrap's first stage unpacked on the workstation, and give it what vmtest/build_image.sh
# gives the amd64 box in its chroot. Prints DANCEBOX-SETUP-OK on the console when all of it
# worked, then powers the guest off (as process 1 it must: nothing else will).
set -euo pipefail
export PATH=/usr/sbin:/usr/bin:/sbin:/bin LC_ALL=C DEBIAN_FRONTEND=noninteractive HOME=/root
SETUP=/dancebox-setup
START=$(date +%s)

finish() {
    local rc=$?
    trap - EXIT
    if [ "$rc" = 0 ]; then
        rm -rf "$SETUP"
        echo "DANCEBOX-SETUP-OK in $(( $(date +%s) - START )) s"
    else
        [ -f /debootstrap/debootstrap.log ] && tail -40 /debootstrap/debootstrap.log
        echo "DANCEBOX-SETUP-FAILED (exit $rc) after $(( $(date +%s) - START )) s"
    fi
    mounts 2>/dev/null || true
    sync
    # /proc stays mounted until the power-off: sysrq is written through it (unmounted first, the
    # power-off failed and the guest only ended by init's panic, the root not cleanly unmounted).
    umount /dev/pts /run /sys 2>/dev/null || true
    mount -o remount,ro / 2>/dev/null || echo "second_stage.sh: the root did not remount read-only"
    sync
    echo o > /proc/sysrq-trigger 2>/dev/null || true
    sleep 60
}
trap finish EXIT

# debootstrap mounts /proc and /sys itself and unmounts them when it exits: mount again after.
mounts() {
    mountpoint -q /proc || mount -t proc proc /proc
    mountpoint -q /sys || mount -t sysfs sys /sys
    mountpoint -q /run || mount -t tmpfs tmpfs /run
    mkdir -p /dev/pts && { mountpoint -q /dev/pts || mount -t devpts devpts /dev/pts; }
}
mounts
echo "second stage: $(nproc) CPUs, $(awk '/MemTotal/ {print $2}' /proc/meminfo) kB"
/debootstrap/debootstrap --second-stage
mounts
echo "second stage done after $(( $(date +%s) - START )) s"

# No service starts while the image is made (bluez's postinst would try).
printf '#!/bin/sh\nexit 101\n' > /usr/sbin/policy-rc.d
chmod 0755 /usr/sbin/policy-rc.d

# QEMU user networking, set by hand: no udev or DHCP client runs yet.
ip link set lo up
ip link set eth0 up
ip addr add 10.0.2.15/24 dev eth0
ip route add default via 10.0.2.2
echo 'nameserver 10.0.2.3' > /etc/resolv.conf

MIRROR=$(cat "$SETUP/mirror")
SUITE=bookworm
if compgen -G "$SETUP/ca/*.crt" >/dev/null; then
    cp "$SETUP"/ca/*.crt /usr/local/share/ca-certificates/
    update-ca-certificates >/dev/null
    printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' > /etc/pip.conf
fi
printf 'deb %s %s main\n' "$MIRROR" "$SUITE" > /etc/apt/sources.list
apt-get update -q
mapfile -t BOX_PACKAGES < "$SETUP/packages"
apt-get install -y -q --no-install-recommends "${BOX_PACKAGES[@]}"
rm -f /usr/sbin/policy-rc.d
echo "box packages done after $(( $(date +%s) - START )) s"

# From here as build_image.sh: identity, network, console, apt sources, interface names.
echo dancebox-vm > /etc/hostname
printf '127.0.0.1\tlocalhost\n127.0.1.1\tdancebox-vm\n' > /etc/hosts
printf 'auto lo\niface lo inet loopback\n\nallow-hotplug eth0\niface eth0 inet dhcp\n' \
    > /etc/network/interfaces
printf '/dev/vda / ext4 errors=remount-ro 0 1\n' > /etc/fstab
printf 'deb %s %s main\ndeb %s %s-updates main\n' "$MIRROR" "$SUITE" "$MIRROR" "$SUITE" \
    > /etc/apt/sources.list
mkdir -p /etc/systemd/network
ln -sf /dev/null /etc/systemd/network/99-default.link

# The technician's account: key login only, sudo without a password.
useradd -m -s /bin/bash -G sudo tech
passwd -d root >/dev/null
install -d -m 0700 -o tech -g tech /home/tech/.ssh
install -m 0600 -o tech -g tech "$SETUP/authorized_keys" /home/tech/.ssh/authorized_keys
echo 'tech ALL=(ALL) NOPASSWD:ALL' > /etc/sudoers.d/tech
chmod 0440 /etc/sudoers.d/tech
mkdir -p /etc/systemd/system/networking.service.d
printf '[Service]\nTimeoutStartSec=60\n' > /etc/systemd/system/networking.service.d/timeout.conf
ln -sf /dev/null /etc/systemd/system/e2scrub_reap.service
rm -f /etc/ssh/ssh_host_*
ssh-keygen -A >/dev/null

for cc in gcc cc c++ clang; do
    if command -v "$cc" >/dev/null; then
        echo "second_stage.sh: a compiler ($cc) is in the image" >&2; exit 1
    fi
done
# The box boots with the initramfs its own dpkg made (MODULES=list: the virtio disk's driver, ext4).
ls /boot/initrd.img-* >/dev/null 2>&1 || update-initramfs -c -k all
rm -f /etc/dpkg/dpkg.cfg.d/dancebox-image-build  # the box's own dpkg syncs again
rm -rf /var/cache/apt/archives/*.deb /var/lib/apt/lists/*_Packages
