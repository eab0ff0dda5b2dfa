#!/bin/sh
# Install the Debian packages the HIL guest harness needs (services/hil/harness.py).
#
# Idempotent: when every package is already installed it returns at once without
# touching apt. Needs root (or sudo) only when something is missing.
#   qemu-system-x86   the software-CPU guest (no recommends: no GUI, no firmware zoo)
#   linux-image-amd64 the full Debian kernel with vcan.ko (NOT -cloud-, which lacks CAN)
#   busybox-static    the initramfs userland
#   cpio              packs the initramfs
#   kmod              modprobe inside the guest (the guest runs on the host's root)
#   iproute2          `ip link add dev vcan0 type vcan` inside the guest
set -eu

PACKAGES="qemu-system-x86 linux-image-amd64 busybox-static cpio kmod iproute2"

missing=""
for pkg in $PACKAGES; do
    status=$(dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null || true)
    case "$status" in
        "install ok installed") ;;
        *) missing="$missing $pkg" ;;
    esac
done

if [ -z "$missing" ]; then
    echo "apt-hil: all HIL packages already installed"
    exit 0
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    SUDO="sudo"
fi

echo "apt-hil: installing:$missing"
export DEBIAN_FRONTEND=noninteractive
# Refresh the index only when it is missing or older than a day.
if [ -z "$(find /var/lib/apt/lists -maxdepth 1 -name '*Packages*' -mtime -1 2>/dev/null | head -n 1)" ]; then
    $SUDO apt-get update -qq
fi
# shellcheck disable=SC2086
if ! $SUDO apt-get install -y -qq --no-install-recommends $missing; then
    # A fresh-looking index can still miss a package: refresh it once and retry.
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq --no-install-recommends $missing
fi
