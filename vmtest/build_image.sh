#!/usr/bin/env bash
# Build the freshly flashed box the appliance test boots: a Debian bookworm root by debootstrap
# with the kernel, systemd, udev, openssh-server, sudo, Python, Mesa and ALSA, and no compiler.
#
#     vmtest/build_image.sh OUT_DIR [amd64|arm64]
#
# OUT_DIR receives rootfs.qcow2 (ext4, no partition table), vmlinuz, initrd.img and the SSH key of
# the technician account `tech` (passwordless sudo, as on a Pi image set up with a user). The
# caller (vmtest/run.py) keys OUT_DIR by a hash of this file, so a changed recipe is a new image.
# Needs root (debootstrap, mknod); writes nothing outside OUT_DIR.
set -euo pipefail

OUT=${1:?usage: build_image.sh OUT_DIR [amd64|arm64]}
ARCH=${2:-amd64}
MIRROR=${DANCEBOX_VM_MIRROR:-http://deb.debian.org/debian}
SUITE=bookworm
SIZE=4G
case "$ARCH" in
    amd64) KERNEL=linux-image-amd64 ;;
    arm64) KERNEL=linux-image-arm64 ;;
    *) echo "build_image.sh: unknown ARCH '$ARCH' (amd64 or arm64)" >&2; exit 2 ;;
esac
# What a box has before dancebox is installed. Mesa (EGL/GLES/GBM and the kms_swrast driver for a
# GPU without 3D), ALSA's tools (arecord checks the sound), kmod (uhid, snd-aloop), Python 3.
PACKAGES=(
    "$KERNEL" systemd systemd-sysv udev dbus kmod iproute2 ifupdown isc-dhcp-client
    openssh-server sudo ca-certificates procps less
    python3 python3-venv
    libegl1 libegl-mesa0 libgles2 libgbm1 libgl1-mesa-dri
    alsa-utils libasound2
)
# The rest of what deploy/install.sh asks apt for, installed here natively by apt in the chroot
# (debootstrap's own resolver misses virtual packages, e.g. python3-pycparser's python3-ply-lex):
# dpkg in the emulated guest spent 8 of install.sh's minutes on them (apt-get update 80 s,
# numpy's byte-compiling 150 s, the venv's own pip 340 s). install.sh still runs in full and
# checks that nothing is missing.
BOX_PACKAGES=(
    python3-pip python3-systemd python3-numpy python3-serial python3-soundfile python3-cffi python3-opengl
    libportaudio2 libsndfile1 libsdl2-2.0-0 libhidapi-hidraw0 libudev1 bluez coreutils
)

if [ "$(id -u)" != 0 ]; then
    echo "build_image.sh: debootstrap needs root (run as root or with sudo)" >&2
    exit 1
fi
mkdir -p "$OUT"
WORK=$(mktemp -d "$OUT/build.XXXXXX")
ROOT=$WORK/root
cleanup() {
    for m in proc sys dev/pts dev; do umount -l "$ROOT/$m" 2>/dev/null || true; done
    rm -rf "$WORK"
}
trap cleanup EXIT

FOREIGN=()
if [ "$ARCH" != "$(dpkg --print-architecture)" ]; then
    # No binfmt here: only the first stage runs now, the second inside the guest at first boot.
    FOREIGN=(--foreign)
fi
INCLUDE=$(IFS=,; echo "${PACKAGES[*]}")
echo "debootstrap $SUITE $ARCH from $MIRROR"
debootstrap --arch="$ARCH" --variant=minbase "${FOREIGN[@]}" --include="$INCLUDE" \
    "$SUITE" "$ROOT" "$MIRROR"

if [ ${#FOREIGN[@]} = 0 ]; then
    mount -t proc proc "$ROOT/proc"
    mount --bind /dev "$ROOT/dev"
    # No service starts inside the chroot (bluez's postinst would try).
    printf '#!/bin/sh\nexit 101\n' > "$ROOT/usr/sbin/policy-rc.d"
    chmod 0755 "$ROOT/usr/sbin/policy-rc.d"
    printf 'deb %s %s main\n' "$MIRROR" "$SUITE" > "$ROOT/etc/apt/sources.list"
    chroot "$ROOT" apt-get update -q
    chroot "$ROOT" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
        "${BOX_PACKAGES[@]}"
    rm -f "$ROOT/usr/sbin/policy-rc.d"
    umount "$ROOT/dev" "$ROOT/proc"
fi

# The box's identity, network (QEMU user networking: DHCP on the first Ethernet) and console.
echo dancebox-vm > "$ROOT/etc/hostname"
printf '127.0.0.1\tlocalhost\n127.0.1.1\tdancebox-vm\n' > "$ROOT/etc/hosts"
printf 'auto lo\niface lo inet loopback\n\nallow-hotplug eth0\niface eth0 inet dhcp\n' \
    > "$ROOT/etc/network/interfaces"
echo 'nameserver 10.0.2.3' > "$ROOT/etc/resolv.conf"
printf '/dev/vda / ext4 errors=remount-ro 0 1\n' > "$ROOT/etc/fstab"
printf 'deb %s %s main\ndeb %s %s-updates main\n' "$MIRROR" "$SUITE" "$MIRROR" "$SUITE" \
    > "$ROOT/etc/apt/sources.list"
# Classic interface names (eth0), so the interfaces file matches whatever QEMU's NIC is called.
mkdir -p "$ROOT/etc/systemd/network"
ln -sf /dev/null "$ROOT/etc/systemd/network/99-default.link"

# The box sits on the workstation's network: trust the same extra certificate authorities (a
# TLS-inspecting proxy's, say), or pip on the box cannot reach PyPI where the workstation can.
if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null && [ ${#FOREIGN[@]} = 0 ]; then
    cp /usr/local/share/ca-certificates/*.crt "$ROOT/usr/local/share/ca-certificates/"
    chroot "$ROOT" update-ca-certificates >/dev/null
    printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' > "$ROOT/etc/pip.conf"
fi

# The technician's account: key login only, sudo without a password.
rm -f "$OUT/id_ed25519" "$OUT/id_ed25519.pub"
ssh-keygen -q -t ed25519 -N '' -C tech@dancebox-test -f "$OUT/id_ed25519"
if [ ${#FOREIGN[@]} = 0 ]; then
    chroot "$ROOT" useradd -m -s /bin/bash -G sudo tech
    chroot "$ROOT" passwd -d root >/dev/null
    install -d -m 0700 -o 1000 -g 1000 "$ROOT/home/tech/.ssh"
    install -m 0600 -o 1000 -g 1000 "$OUT/id_ed25519.pub" "$ROOT/home/tech/.ssh/authorized_keys"
fi
echo 'tech ALL=(ALL) NOPASSWD:ALL' > "$ROOT/etc/sudoers.d/tech"
chmod 0440 "$ROOT/etc/sudoers.d/tech"
# Fast, quiet boots: no waiting for a network that user networking always has.
mkdir -p "$ROOT/etc/systemd/system/networking.service.d"
printf '[Service]\nTimeoutStartSec=60\n' > "$ROOT/etc/systemd/system/networking.service.d/timeout.conf"
# e2scrub_reap (an LVM snapshot sweep) takes a minute of an emulated boot and has nothing to do.
ln -sf /dev/null "$ROOT/etc/systemd/system/e2scrub_reap.service"
# SSH host keys are made at build time (no entropy wait at first boot), unique per image.
if [ ${#FOREIGN[@]} = 0 ]; then
    rm -f "$ROOT"/etc/ssh/ssh_host_*
    chroot "$ROOT" ssh-keygen -A >/dev/null
    # No compiler on the box, as on a flashed image: fail the build if one slipped in.
    for cc in gcc cc c++ clang; do
        if chroot "$ROOT" sh -c "command -v $cc" >/dev/null; then
            echo "build_image.sh: a compiler ($cc) is in the image" >&2; exit 1
        fi
    done
    rm -rf "$ROOT"/var/cache/apt/archives/*.deb "$ROOT"/var/lib/apt/lists/*_Packages
fi

cp -L "$ROOT/vmlinuz" "$OUT/vmlinuz.tmp" 2>/dev/null || cp "$(ls "$ROOT"/boot/vmlinuz-* | tail -1)" "$OUT/vmlinuz.tmp"
if [ ${#FOREIGN[@]} = 0 ]; then
    cp -L "$ROOT/initrd.img" "$OUT/initrd.img.tmp" 2>/dev/null || cp "$(ls "$ROOT"/boot/initrd.img-* | tail -1)" "$OUT/initrd.img.tmp"
fi
for m in proc sys dev/pts dev; do umount -l "$ROOT/$m" 2>/dev/null || true; done
mkfs.ext4 -q -F -L dancebox -d "$ROOT" "$WORK/rootfs.raw" "$SIZE"
qemu-img convert -O qcow2 "$WORK/rootfs.raw" "$OUT/rootfs.qcow2.tmp"
mv "$OUT/vmlinuz.tmp" "$OUT/vmlinuz"
[ -e "$OUT/initrd.img.tmp" ] && mv "$OUT/initrd.img.tmp" "$OUT/initrd.img"
mv "$OUT/rootfs.qcow2.tmp" "$OUT/rootfs.qcow2"
echo "image ready in $OUT"
