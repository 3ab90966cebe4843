# Every target does its own set-up on a fresh Debian machine: Debian packages, the virtual
# environment, the project with its extras. The README names two of them: `make demo`, `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DATA ?= $(or $(DANCEBOX_DATA),../shared/data)
export DANCEBOX_DATA := $(abspath $(DATA))

# Debian packages: systemd-python builds against libsystemd; EGL/GLES from Mesa for the display
# (offscreen here, KMS on the box); portaudio for sounddevice; ffmpeg for MP4 renders; OpenSSH for
# deployment and its loopback tests; SDL2 for the HDMI (kmsdrm) and window backends; a compiler,
# the Python headers and venv for a Debian python3 (systemd-python builds from source).
DEBIAN_PACKAGES := libsystemd-dev pkg-config build-essential python3-dev python3-venv \
	ffmpeg openssh-server openssh-client liblo-tools \
	libportaudio2 libegl1 libegl-mesa0 libgles2 libgl1-mesa-dri libgbm1 libsdl2-2.0-0 \
	libsndfile1 systemd shellcheck
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

# The Debian packages of $(1) that are not installed yet, installed.
define apt_install
@missing=$$(for p in $(1); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null \
	| grep -q '^install ok installed' || echo $$p; done); \
if [ -n "$$missing" ]; then \
	echo "installing Debian packages: $$missing"; \
	$(SUDO) apt-get update -q && \
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -q --no-install-recommends $$missing; \
fi
endef

.PHONY: setup debian venv test demo bench clean appliance-test
setup: debian venv

debian: .stamp-debian
.stamp-debian: Makefile
	$(call apt_install,$(DEBIAN_PACKAGES))
	@touch $@

venv: .stamp-venv
.stamp-venv: pyproject.toml .stamp-debian
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[offline,device,test]'
	$(BIN)/python -m offline_tools.music_analysis  # compiles and caches librosa's numba kernels once
	$(BIN)/python -c 'from offline_tools.numba_guard import import_compiled as c; c("offline_tools._build_kernels")'  # the build's
	@touch $@

test: setup
	$(BIN)/python -m pytest -n 2 -q

demo: setup
	$(BIN)/python -m offline_tools.demo --data "$(DANCEBOX_DATA)" --out out

# valgrind: bench_engine.py --instructions counts the decisions' instructions under callgrind.
BENCH_PACKAGES := valgrind
bench: setup
	$(call apt_install,$(BENCH_PACKAGES))
	for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

# The booted-box test (vmtest/): a Debian bookworm box in QEMU, installed and deployed to as a
# technician would, its devices at the kernel, its faults. The image is cached in
# ~/.cache/dancebox/vm-ARCH-HASH (rebuilt when its recipe changes); out/appliance/ gets
# report.json and the screen dumps. ARCH=arm64 (the Pi's): the same image made without binfmt
# (debootstrap's second stage inside an emulated aarch64 guest, hence cpio, modinfo and debugfs
# for its boot), install, deploy, `ctl status` and a 30 s run, in out/appliance-arm64/.
ARCH ?= amd64
VM_OUT := out/$(if $(filter arm64,$(ARCH)),appliance-arm64,appliance)
VM_PACKAGES := qemu-system-x86 qemu-system-arm qemu-utils debootstrap openssh-client \
	cpio kmod e2fsprogs curl
appliance-test: setup
	$(call apt_install,$(VM_PACKAGES))
	$(SUDO) env PATH="$$PATH" DANCEBOX_DATA="$(DANCEBOX_DATA)" $(abspath $(BIN))/python -m vmtest.run --arch $(ARCH) --out $(VM_OUT) $(if $(POWERCUTS),--power-cuts $(POWERCUTS))

clean:
	rm -rf $(VENV) .stamp-* out .cache
