#!/usr/bin/env bash
# Build the arm64 box (the Pi's architecture) the appliance test boots: the same Debian bookworm
# root as vmtest/build_image.sh (its package lists are read from there), made without binfmt.
#
#     vmtest/build_image_arm64.sh OUT_DIR
#
# debootstrap's first stage runs here (--foreign: it only unpacks); the second stage, the box's
# remaining packages, the technician's account and the SSH keys are done inside an emulated
# aarch64 guest (qemu-system-aarch64 -M virt -cpu max, TCG) booted once from the half-made root
# with vmtest/guest/second_stage.sh as its first process, which powers it off when done. The guest
# boots Debian's arm64 kernel with a small initrd made here (busybox and the modules for the
# virtio disk, network and ext4), since the root has no initramfs until its second stage.
# OUT_DIR receives what build_image.sh makes: rootfs.qcow2, vmlinuz, initrd.img, id_ed25519.
# vmtest/run.py keys OUT_DIR by a hash of this file, build_image.sh and second_stage.sh.
# Needs root, qemu-system-aarch64, cpio, kmod's modinfo, debugfs; writes nothing outside OUT_DIR.
set -euo pipefail

OUT=${1:?usage: build_image_arm64.sh OUT_DIR}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
MIRROR=${DANCEBOX_VM_MIRROR:-http://deb.debian.org/debian}
SUITE=bookworm
SIZE=4G
# shellcheck disable=SC2034  # named in the PACKAGES read below
KERNEL=linux-image-arm64
# Hours, not minutes: dpkg under emulation installs a few hundred packages.
SETUP_TIMEOUT=${DANCEBOX_VM_SETUP_TIMEOUT:-10800}
# One package list for both architectures: PACKAGES and BOX_PACKAGES as build_image.sh has them.
eval "$(sed -n '/^PACKAGES=(/,/^)/p; /^BOX_PACKAGES=(/,/^)/p' "$HERE/build_image.sh")"
if [ ${#PACKAGES[@]} -lt 5 ] || [ ${#BOX_PACKAGES[@]} -lt 5 ]; then
    echo "build_image_arm64.sh: no package lists found in $HERE/build_image.sh" >&2; exit 1
fi

if [ "$(id -u)" != 0 ]; then
    echo "build_image_arm64.sh: debootstrap needs root (run as root or with sudo)" >&2
    exit 1
fi
for tool in debootstrap qemu-system-aarch64 qemu-img cpio modinfo debugfs e2fsck mkfs.ext4 curl; do
    command -v "$tool" >/dev/null || { echo "build_image_arm64.sh: $tool is missing" >&2; exit 1; }
done
mkdir -p "$OUT"
WORK=$(mktemp -d "$OUT/build.XXXXXX")
ROOT=$WORK/root
trap 'rm -rf "$WORK"' EXIT

INCLUDE=$(IFS=,; echo "${PACKAGES[*]}")
echo "debootstrap (first stage) $SUITE arm64 from $MIRROR"
debootstrap --arch=arm64 --variant=minbase --foreign --include="$INCLUDE" "$SUITE" "$ROOT" "$MIRROR"

# The kernel, unpacked here for its image and modules: the guest boots it before dpkg has run.
KDEB=$(find "$ROOT/var/cache/apt/archives" -name 'linux-image-[0-9]*_arm64.deb' | sort -V | tail -1)
dpkg-deb -x "$KDEB" "$WORK/kernel"
KVER=$(basename "$(ls -d "$WORK"/kernel/lib/modules/*)")
MODDIR=$WORK/kernel/lib/modules/$KVER

# Busybox for the initrd, fetched from the same mirror (not installed on the box).
BUSYBOX=$(awk '/^Package: busybox-static$/ {p=1} p && /^Filename:/ {print $2; exit}' \
    "$ROOT"/var/lib/apt/lists/*_binary-arm64_Packages)
curl -fsS -o "$WORK/busybox.deb" "$MIRROR/$BUSYBOX"
dpkg-deb -x "$WORK/busybox.deb" "$WORK/busybox"

# The modules in load order (dependencies and soft pre-dependencies first).
declare -A SEEN=()
ORDER=()
add_module() {
    local name=$1 file dep
    name=${name//-/_}
    [ -n "${SEEN[$name]:-}" ] && return
    SEEN[$name]=1
    file=$(grep -E "/$name\.ko$" "$MODDIR/modules.order" || true)
    [ -n "$file" ] || return 0  # built in
    for dep in $(modinfo -F depends "$MODDIR/$file" | tr , ' ') \
               $(modinfo -F softdep "$MODDIR/$file" | sed -n 's/.*pre: *//p' | sed 's/post:.*//'); do
        add_module "${dep#crypto-}"
    done
    ORDER+=("$file")
}
ROOT_MODULES="virtio_pci virtio_blk crc32c_generic ext4"  # the box's initramfs loads these too
for m in $ROOT_MODULES virtio_net; do add_module "$m"; done

INITRD=$WORK/initrd
mkdir -p "$INITRD/bin" "$INITRD/modules"
cp "$WORK/busybox/bin/busybox" "$INITRD/bin/busybox"
for f in "${ORDER[@]}"; do cp "$MODDIR/$f" "$INITRD/modules/"; basename "$f"; done > "$INITRD/modules.list"
cat > "$INITRD/init" <<'EOF'
#!/bin/busybox sh
/bin/busybox --install -s /bin
mkdir -p /proc /sys /dev /newroot
mount -t devtmpfs dev /dev
for m in $(cat /modules.list); do insmod /modules/$m || echo "initrd: insmod $m failed"; done
i=0
while [ ! -b /dev/vda ] && [ $i -lt 150 ]; do sleep 0.2; i=$((i + 1)); done
mount -t ext4 /dev/vda /newroot || { echo "initrd: cannot mount /dev/vda"; poweroff -f; }
mount --move /dev /newroot/dev
exec switch_root /newroot /bin/bash /dancebox-setup/second_stage.sh
EOF
chmod 0755 "$INITRD/init"
(cd "$INITRD" && find . | cpio -o -H newc --quiet | gzip -1) > "$WORK/stage-initrd.gz"

# What the guest needs for its setup: the script, the box's packages, the mirror, the key, the
# workstation's extra certificate authorities (as build_image.sh: pip on the box must reach PyPI).
SETUP=$ROOT/dancebox-setup
mkdir -p "$SETUP/ca"
cp "$HERE/guest/second_stage.sh" "$SETUP/"
printf '%s\n' "${BOX_PACKAGES[@]}" > "$SETUP/packages"
printf '%s\n' "$MIRROR" > "$SETUP/mirror"
rm -f "$OUT/id_ed25519" "$OUT/id_ed25519.pub"
ssh-keygen -q -t ed25519 -N '' -C tech@dancebox-test -f "$OUT/id_ed25519"
cp "$OUT/id_ed25519.pub" "$SETUP/authorized_keys"
if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
    cp /usr/local/share/ca-certificates/*.crt "$SETUP/ca/"
fi

# Speed under emulation. dpkg without an fsync per file (the guest is synced and powered off
# cleanly; second_stage.sh removes the setting). An initramfs with only the modules this virtual
# machine's root needs: with Debian's MODULES=most, mkinitramfs ran 29 minutes under TCG on the
# loaded workstation, and dpkg runs it twice (the kernel's postinst, initramfs-tools' trigger).
# MODULES=list with a hook that names them, not MODULES=dep: dep reads the running system's
# sysfs, which debootstrap's second stage does not give the kernel's postinst ("MODULES dep
# requires mounted sysfs on /sys", the kernel left unconfigured). The hook stays in the image, so
# a kernel update on the box makes an initramfs that mounts its root again.
mkdir -p "$ROOT/etc/dpkg/dpkg.cfg.d" "$ROOT/etc/initramfs-tools/conf.d" "$ROOT/etc/initramfs-tools/hooks"
echo force-unsafe-io > "$ROOT/etc/dpkg/dpkg.cfg.d/dancebox-image-build"
echo MODULES=list > "$ROOT/etc/initramfs-tools/conf.d/dancebox-vm.conf"
cat > "$ROOT/etc/initramfs-tools/hooks/dancebox-vm" <<HOOK
#!/bin/sh
# The dancebox VM image: load the drivers of a QEMU virt machine's root (virtio disk, ext4).
case "\$1" in prereqs) exit 0;; esac
. /usr/share/initramfs-tools/hook-functions
for module in $ROOT_MODULES; do force_load "\$module"; done
HOOK
chmod 0755 "$ROOT/etc/initramfs-tools/hooks/dancebox-vm"
# The first stage leaves /proc a symbolic link to the workstation's (for a chroot); the guest
# mounts its own there.
if [ -L "$ROOT/proc" ]; then rm "$ROOT/proc" && mkdir "$ROOT/proc"; fi
RAW=$WORK/rootfs.raw
mkfs.ext4 -q -F -L dancebox -d "$ROOT" "$RAW" "$SIZE"
rm -rf "$ROOT"
echo "second stage inside the arm64 guest (TCG; console in $OUT/setup-console.log)"
# No network ROM (qemu-system-arm only recommends ipxe-qemu): the kernel is booted directly.
timeout "$SETUP_TIMEOUT" qemu-system-aarch64 -M virt -cpu max,pauth-impdef=on -accel tcg,thread=multi \
    -smp 2 -m 2048 -kernel "$WORK/kernel/boot/vmlinuz-$KVER" -initrd "$WORK/stage-initrd.gz" \
    -append "console=ttyAMA0 rdinit=/init panic=-1 loglevel=4" \
    -drive "file=$RAW,if=virtio,format=raw,cache=unsafe" \
    -netdev user,id=net0 -device virtio-net-pci,netdev=net0,romfile= \
    -device virtio-rng-pci -display none -monitor none -serial "file:$OUT/setup-console.log" \
    -no-reboot </dev/null || { echo "build_image_arm64.sh: the setup guest failed or timed out" >&2; exit 1; }
if ! grep -q '^DANCEBOX-SETUP-OK' "$OUT/setup-console.log"; then
    echo "build_image_arm64.sh: the setup inside the guest failed; console tail:" >&2
    tail -30 "$OUT/setup-console.log" >&2
    exit 1
fi

# The root as the kernel left it, its journal replayed: debugfs reads the file system's own
# structures, which before the replay may not yet hold the last files written. (e2fsck: 0 clean,
# 1 repaired; more is an error.) Each step says what failed: under set -e a failed pipeline in
# an assignment ends the script without a word, which one build did after 45 minutes.
fsck_status=0
e2fsck -fy "$RAW" >"$WORK/e2fsck.log" 2>&1 || fsck_status=$?
if [ "$fsck_status" -gt 1 ]; then
    echo "build_image_arm64.sh: e2fsck found the image's file system broken (status $fsck_status):" >&2
    tail -20 "$WORK/e2fsck.log" >&2; exit 1
fi
# The kernel and initramfs the box's own dpkg installed, read out of its file system.
BOOT=$(debugfs -R "ls -p /boot" "$RAW" 2>/dev/null | awk -F/ '{print $6}' || true)
VMLINUZ=$(printf '%s\n' "$BOOT" | grep '^vmlinuz-' | sort -V | tail -1 || true)
INITRAMFS=$(printf '%s\n' "$BOOT" | grep '^initrd.img-' | sort -V | tail -1 || true)
if [ -z "$VMLINUZ" ] || [ -z "$INITRAMFS" ]; then
    echo "build_image_arm64.sh: no kernel/initrd in the image's /boot: $(echo $BOOT)" >&2; exit 1
fi
debugfs -R "dump /boot/$VMLINUZ $OUT/vmlinuz.tmp" "$RAW" 2>/dev/null
debugfs -R "dump /boot/$INITRAMFS $OUT/initrd.img.tmp" "$RAW" 2>/dev/null
if [ ! -s "$OUT/vmlinuz.tmp" ] || [ ! -s "$OUT/initrd.img.tmp" ]; then
    echo "build_image_arm64.sh: could not read $VMLINUZ and $INITRAMFS out of the image" >&2; exit 1
fi
qemu-img convert -O qcow2 "$RAW" "$OUT/rootfs.qcow2.tmp"
mv "$OUT/vmlinuz.tmp" "$OUT/vmlinuz"
mv "$OUT/initrd.img.tmp" "$OUT/initrd.img"
mv "$OUT/rootfs.qcow2.tmp" "$OUT/rootfs.qcow2"
echo "image ready in $OUT ($VMLINUZ)"
