#!/bin/sh
# Create and bring up virtual SocketCAN interfaces, for machines whose kernel has vcan.
#
# Usage:  sudo hil/setup-vcan.sh [IFACE ...]      (default: vcan0)
#
# Idempotent: an interface that already exists is left as it is and only brought up, so this
# is safe to run from a boot script or before every test session.  With vcan0 up,
# tests/test_vbus.py also runs its back-to-back suite against interface="socketcan"
# (otherwise those cases are skipped), and the controller can be pointed at
# interface: socketcan / channel: vcan0 instead of the bilateral virtual bus.
#
# Kernels without vcan (like CI's) need nothing here: can.Bus(interface="bilateral") is the
# same bus in user space.
set -eu

[ "$#" -gt 0 ] || set -- vcan0

if [ "$(id -u)" -ne 0 ]; then
    echo "setup-vcan.sh: needs root (modprobe, ip link); try: sudo $0 $*" >&2
    exit 1
fi

# Built-in vcan shows up under /sys/module too, so only load it when it is really absent.
if [ ! -d /sys/module/vcan ]; then
    if ! modprobe vcan; then
        echo "setup-vcan.sh: this kernel has no vcan module (CONFIG_CAN_VCAN);" \
             "use interface=bilateral instead" >&2
        exit 1
    fi
fi

for dev in "$@"; do
    if ip link show dev "$dev" >/dev/null 2>&1; then
        # An existing non-vcan interface of that name is someone else's: leave it alone.
        if ! ip -details link show dev "$dev" | grep -qw vcan; then
            echo "setup-vcan.sh: $dev exists and is not a vcan interface; not touching it" >&2
            exit 1
        fi
    else
        ip link add dev "$dev" type vcan
    fi
    ip link set dev "$dev" up
    echo "$dev: up"
done
