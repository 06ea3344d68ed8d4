#!/usr/bin/env bash
# Install what the SocketCAN VM test (tests/test_vm_socketcan.py) needs, as root:
#   Debian packages  linux-image-amd64 (a kernel with CAN, CAN_RAW, CAN_VCAN as modules),
#                    qemu-system-x86, busybox-static (virtme-ng builds its initramfs with it),
#                    can-utils, kmod, iproute2;
#   virtme-ng        from PyPI, into a venv of its own (.ci/.vng-venv) so that its
#                    dependencies never touch the project's pinned ones.
# Idempotent: what is already there is not installed again. Prints the PATH entry to use and
# the time it took. Usage: .ci/vm_deps.sh   (then: export PATH="$PWD/.ci/.vng-venv/bin:$PATH")
set -euo pipefail
cd "$(dirname "$0")/.."
export DEBIAN_FRONTEND=noninteractive PIP_DISABLE_PIP_VERSION_CHECK=1

VNG_VERSION=1.42
VNG_VENV=.ci/.vng-venv
APT_PACKAGES=(linux-image-amd64 qemu-system-x86 busybox-static can-utils kmod iproute2)
start=$(date +%s)

if [ "$(id -u)" -ne 0 ]; then
    echo "vm_deps: must run as root (it installs Debian packages)" >&2
    exit 1
fi

missing=()
for pkg in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" \
        || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "vm_deps: apt-get install ${missing[*]}"
    apt-get update -q
    # --no-install-recommends keeps out qemu's GUI and firmware extras and the kernel's
    # firmware packages; the VM needs none of them.
    apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

if ! "$VNG_VENV/bin/vng" --version 2>/dev/null | grep -q "$VNG_VERSION"; then
    echo "vm_deps: virtme-ng==$VNG_VERSION into $VNG_VENV"
    rm -rf "$VNG_VENV"
    python3 -m venv "$VNG_VENV"
    "$VNG_VENV/bin/pip" install -q "virtme-ng==$VNG_VERSION"
fi

kernel=$(find /boot -maxdepth 1 -name 'vmlinuz-*' | sort -V | tail -n 1)
if [ -z "$kernel" ]; then
    echo "vm_deps: no /boot/vmlinuz-* after installing linux-image-amd64" >&2
    exit 1
fi
echo "vm_deps: kernel $kernel, $("$VNG_VENV/bin/vng" --version), $(( $(date +%s) - start )) s"
echo "vm_deps: put $PWD/$VNG_VENV/bin on PATH"
