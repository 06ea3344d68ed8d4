#!/usr/bin/env bash
# Create and raise virtual CAN (vcan) interfaces for hilcan.
#
#   vcan_setup/setup_vcan.sh [--fd] [-q LEN] [NAME...]   (default NAME: vcan0; needs root)
#
# Loads the vcan module, then for each NAME: `ip link add dev NAME type vcan` unless it exists,
# sets its MTU to classic CAN's 16 (a vcan starts as CAN FD, 72; --fd keeps 72) like a real
# classic controller's can0, optionally `ip link set NAME txqueuelen LEN`, and raises it. Idempotent: interfaces
# that already exist are kept, and when every NAME is already an up CAN interface nothing needs
# root. When it cannot (no CAN in the kernel, no vcan module, not root) it exits non-zero and
# says why and what to do instead. `hilcan vcan check NAME` reports without changing anything.
#
# Exit status: 0 all interfaces up; 2 usage; 3 no CAN in this kernel; 4 no vcan module;
# 5 not root; 6 a NAME exists but is not CAN; 7 an ip command failed.
set -euo pipefail

readonly ARPHRD_CAN=280

usage() {
    sed -n 's/^#   //p' "$0" >&2
    exit 2
}

# The same advice as `hilcan vcan check` (vcan_setup/check.py NO_SOCKETCAN_ADVICE).
advice() {
    cat >&2 <<'EOF'
instead, without SocketCAN:
  hilcan run                      (the embedded in-process bus; nodes in one process)
  or python-can's udp_multicast, only inside a private network namespace:
  unshare -rn sh -c 'ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo &&
    hilcan run --interface udp_multicast --channel 239.74.163.2'
EOF
}

fail() {
    local status=$1
    shift
    echo "setup_vcan: $*" >&2
    exit "$status"
}

txqueuelen=""
mtu=16
names=()
while [ $# -gt 0 ]; do
    case $1 in
    -q | --txqueuelen)
        [ $# -ge 2 ] || usage
        txqueuelen=$2
        [[ $txqueuelen =~ ^[0-9]+$ ]] || fail 2 "txqueuelen must be a number: $txqueuelen"
        shift 2
        ;;
    --fd)
        mtu=72
        shift
        ;;
    -h | --help) usage ;;
    -*) usage ;;
    *)
        [[ $1 =~ ^[A-Za-z0-9_.-]{1,15}$ ]] || fail 2 "not an interface name: $1"
        names+=("$1")
        shift
        ;;
    esac
done
[ ${#names[@]} -gt 0 ] || names=(vcan0)

kernel=$(uname -r)

# The kernel configuration, when the kernel publishes it: "y", "m" or "" per option.
kernel_config_source=""
if [ -r /proc/config.gz ] && command -v zcat >/dev/null; then
    kernel_config_source=/proc/config.gz
elif [ -r "/boot/config-$kernel" ]; then
    kernel_config_source=/boot/config-$kernel
fi
config_value() {
    local read=cat
    [ "$kernel_config_source" = /proc/config.gz ] && read=zcat
    "$read" "$kernel_config_source" | sed -n "s/^$1=\(.*\)$/\1/p"
}

is_ready() { # NAME: an existing CAN interface, administratively up, with the MTU asked for
    [ -d "/sys/class/net/$1" ] || return 1
    [ "$(cat "/sys/class/net/$1/type")" = "$ARPHRD_CAN" ] || return 1
    [ "$(cat "/sys/class/net/$1/mtu")" = "$mtu" ] || return 1
    (($(cat "/sys/class/net/$1/flags") & 1))
}

report() {
    local name
    for name in "${names[@]}"; do
        echo "$name: up, mtu $(cat "/sys/class/net/$name/mtu")," \
            "txqueuelen $(cat "/sys/class/net/$name/tx_queue_len")"
    done
}

all_up=1
for name in "${names[@]}"; do
    is_ready "$name" || all_up=0
done
if [ $all_up = 1 ] && [ -z "$txqueuelen" ]; then
    report
    exit 0
fi

# 1. Does this kernel have CAN at all?
if [ -n "$kernel_config_source" ]; then
    can=$(config_value CONFIG_CAN)
    if [ -z "$can" ]; then
        echo "setup_vcan: no CAN in this kernel: CONFIG_CAN is not set" \
            "($kernel_config_source, kernel $kernel); vcan interfaces cannot be created here" >&2
        advice
        exit 3
    fi
    vcan=$(config_value CONFIG_CAN_VCAN)
    if [ -z "$vcan" ]; then
        echo "setup_vcan: this kernel has CAN but no vcan driver: CONFIG_CAN_VCAN is not set" \
            "($kernel_config_source, kernel $kernel)" >&2
        advice
        exit 4
    fi
else
    vcan=""
fi

# 2. Is the vcan driver there (built in, loaded, or a module modprobe can find)?
if [ "$vcan" != y ] && [ ! -d /sys/module/vcan ]; then
    if ! command -v modprobe >/dev/null; then
        fail 4 "vcan is not loaded and there is no modprobe (Debian: apt-get install kmod)"
    fi
    if ! probe=$(modprobe -n vcan 2>&1); then
        echo "setup_vcan: no CAN in this kernel: no vcan module for kernel $kernel" \
            "(${probe:-modprobe -n vcan failed})" >&2
        advice
        exit 4
    fi
fi

# 3. Everything from here on changes the system.
if [ "$(id -u)" -ne 0 ]; then
    fail 5 "creating or changing CAN interfaces needs root: run sudo $0 ${names[*]}"
fi
if [ "$vcan" != y ] && [ ! -d /sys/module/vcan ]; then
    modprobe vcan || fail 4 "modprobe vcan failed (kernel $kernel)"
fi
command -v ip >/dev/null || fail 7 "no ip command (Debian: apt-get install iproute2)"

for name in "${names[@]}"; do
    if [ -d "/sys/class/net/$name" ]; then
        type=$(cat "/sys/class/net/$name/type")
        [ "$type" = "$ARPHRD_CAN" ] \
            || fail 6 "$name exists but is not a CAN interface (link type $type, CAN is 280)"
    else
        ip link add dev "$name" type vcan || fail 7 "ip link add dev $name type vcan failed"
    fi
    if [ "$(cat "/sys/class/net/$name/mtu")" != "$mtu" ]; then
        # A vcan's MTU can change only while it is down.
        ip link set down "$name" && ip link set "$name" mtu "$mtu" \
            || fail 7 "ip link set $name mtu $mtu failed"
    fi
    if [ -n "$txqueuelen" ]; then
        ip link set "$name" txqueuelen "$txqueuelen" \
            || fail 7 "ip link set $name txqueuelen $txqueuelen failed"
    fi
    ip link set up "$name" || fail 7 "ip link set up $name failed"
done
report
