#!/usr/bin/env bash
# Install dancebox on a box running Raspberry Pi OS (Debian bookworm), from a checkout of the repo:
#
#     sudo deploy/install.sh            install, enable the service (started at next boot)
#     sudo deploy/install.sh --start    ... and start it now
#     deploy/install.sh --dry-run       print what would be done, change nothing
#     sudo deploy/install.sh --read-only-root [--data-device=/dev/mmcblk0p3]
#                                       ... and make / read-only under a RAM overlay (songs stay
#                                       writable on their own partition); --writable-root undoes it
#
# What it does: Debian packages; a virtual environment in /opt/dancebox with dancebox and its
# device extras (no librosa: databases are built on a workstation); the `dancebox` service user
# (sysusers.d) and its state directories (tmpfiles.d); the udev rule for the Wii Remote and serial
# IMUs; the default config in /etc/dancebox; the systemd unit from this repo. Running it again
# upgrades dancebox in place and keeps an edited config (an unedited one of an earlier release is
# replaced by this release's). See docs/installing.md.
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PREFIX=/opt/dancebox            # the unit's ExecStart points here
CONFIG_DIR=/etc/dancebox
STATE_DIR=/var/lib/dancebox

# Runtime libraries the device extras load. No compiler: a box has none, and nothing here is
# built from source (systemd's Python bindings are Debian's python3-systemd, seen by the venv
# through --system-site-packages, as are numpy, pyserial, soundfile and PyOpenGL from Debian, compiled
# already: pip on a Pi builds nothing and fetches only the rest as wheels).
APT_PACKAGES=(
    python3 python3-venv python3-pip python3-systemd python3-numpy python3-serial python3-soundfile python3-cffi
    python3-opengl
    libportaudio2 libsndfile1 alsa-utils
    libegl1 libegl-mesa0 libgles2 libgbm1 libgl1-mesa-dri libsdl2-2.0-0
    libhidapi-hidraw0 libudev1 bluez
    openssh-server coreutils
)

DRY_RUN=0
START=0
APT=1
READ_ONLY_ROOT=""
DATA_DEVICE=""
for arg in "$@"; do
    case "$arg" in
        --dry-run) DRY_RUN=1 ;;
        --start) START=1 ;;
        --no-apt) APT=0 ;;
        --read-only-root) READ_ONLY_ROOT=1 ;;
        --writable-root) READ_ONLY_ROOT=0 ;;
        --data-device=*) DATA_DEVICE=${arg#*=} ;;
        -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
        *) echo "install.sh: unknown option '$arg' (try --help)" >&2; exit 2 ;;
    esac
done

run() {
    # Every change goes through here, so --dry-run shows exactly what a real run does.
    echo "+ $*"
    if [ "$DRY_RUN" = 0 ]; then
        "$@"
    fi
}

if [ "$DRY_RUN" = 0 ] && [ "$(id -u)" != 0 ]; then
    echo "install.sh: run as root: sudo $0 $*" >&2
    exit 1
fi
if [ ! -f "$REPO/pyproject.toml" ] || [ ! -f "$REPO/deploy/dancebox.service" ]; then
    echo "install.sh: $REPO does not look like a dancebox checkout (no pyproject.toml)" >&2
    exit 1
fi

# The packages not installed yet. apt-get update (minutes on a slow box, and a network it may not
# have) runs only when something is missing: running install.sh again to upgrade dancebox skips it.
missing_packages() {
    local p
    for p in "$@"; do
        dpkg-query -W -f='${Status}\n' "$p" 2>/dev/null | grep -q '^install ok installed' || echo "$p"
    done
}

if [ "$APT" = 1 ]; then
    mapfile -t MISSING < <(missing_packages "${APT_PACKAGES[@]}")
    if [ ${#MISSING[@]} = 0 ]; then
        echo "Debian packages: all ${#APT_PACKAGES[@]} installed already"
    else
        run apt-get update -q
        run env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${MISSING[@]}"
    fi
fi

# The service user first: the udev rule and the directories name its group.
run install -D -m 0644 "$REPO/deploy/sysusers.d/dancebox.conf" /etc/sysusers.d/dancebox.conf
run systemd-sysusers /etc/sysusers.d/dancebox.conf
run install -D -m 0644 "$REPO/deploy/tmpfiles.d/dancebox.conf" /etc/tmpfiles.d/dancebox.conf
run systemd-tmpfiles --create /etc/tmpfiles.d/dancebox.conf

# The person installing deploys databases over SSH and uses `dancebox ctl`: both need the group.
ADMIN_USER=${SUDO_USER:-}
if [ -n "$ADMIN_USER" ] && [ "$ADMIN_USER" != root ]; then
    run usermod -aG dancebox "$ADMIN_USER"
fi

# A venv owned by root: the service user can run it but not change it. It sees Debian's
# python3-systemd (an older install without the flag gets it added: venv keeps the packages),
# and Debian's pip, compiled already: a venv's own copy of pip takes minutes to unpack and
# byte-compile on a slow box (5.5 of them on an emulated one).
run python3 -m venv --system-site-packages --without-pip "$PREFIX"
# Built with Debian's setuptools and wheel (python3-pip's dependencies): an isolated build would
# fetch a newer setuptools and byte-compile it first, minutes on a slow box.
run "$PREFIX/bin/python" -m pip install -q --upgrade --no-build-isolation "${REPO}[device]"
run ln -sf "$PREFIX/bin/dancebox" /usr/local/bin/dancebox
run install -D -m 0644 "$REPO/docs/installing.md" "$PREFIX/share/doc/dancebox/installing.md"

# The config: installed when there is none, upgraded when it is an earlier release's never edited,
# kept (with this release's beside it) when someone edited it.
# shellcheck disable=SC1091  # (shellcheck -x deploy/install.sh follows it)
. "$REPO/deploy/install-config.sh"
config_setup

run install -D -m 0644 "$REPO/deploy/99-dancebox-wiimote.rules" /etc/udev/rules.d/99-dancebox-wiimote.rules
run udevadm control --reload
# Apply it to a remote or adapter that is already connected.
run udevadm trigger --action=change --subsystem-match=hidraw --subsystem-match=tty

# Screen (console blanking, HDMI mode), BlueZ for Wii Remotes, the optional read-only root.
# shellcheck disable=SC1091  # (shellcheck -x deploy/install.sh follows it)
. "$REPO/deploy/install-gallery.sh"
gallery_setup "$READ_ONLY_ROOT" "$DATA_DEVICE"

run install -D -m 0644 "$REPO/deploy/dancebox.service" /etc/systemd/system/dancebox.service
run systemctl daemon-reload
run systemctl enable dancebox.service
if [ "$START" = 1 ]; then
    run systemctl restart dancebox.service
fi

echo "dancebox installed in $PREFIX; config $CONFIG_DIR/config.toml; databases go to $STATE_DIR/songs."
if [ -n "$ADMIN_USER" ] && [ "$ADMIN_USER" != root ]; then
    echo "$ADMIN_USER was added to group dancebox: log in again for it to take effect."
fi
echo "Next: pair the Wii Remote (docs/installing.md), then from the workstation:"
echo "  dancebox-deploy --host ${ADMIN_USER:-USER}@$(hostname) SONG.dbx --song SONG.wav --activate"
