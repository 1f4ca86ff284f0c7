#!/bin/sh
# Create and bring up a veth pair for the EtherCAT emulator: the controller's end and the
# drives' end of one virtual cable.
#
# Usage:  sudo hil/setup-veth.sh [MASTER [DRIVES]]      (default: ecat0 ecat0s)
#
# Then:   bilateral hil hil/rig-ecat.yaml --bus ethercat --interface ecat0s &   # the drives
#         bilateral run hil/rig-ecat.yaml                # the controller (ethercat.interface: ecat0)
#
# A veth pair is two interfaces whose frames cross to each other, so an EtherCAT frame the
# master sends on ecat0 reaches the emulator on ecat0s, and its answer comes back.  Both ends
# are brought up with no IP address, multicast and IPv6 off, so the kernel itself puts no
# frames of its own (router solicitations, IGMP) on the link for the emulator to count as
# foreign.
#
# Idempotent: a pair that already exists is left as it is and only brought up, so this is safe
# to run from a boot script or before every test session.  Remove it with
# `ip link del ecat0` (deleting one end deletes both).
set -eu

master=${1:-ecat0}
drives=${2:-${master}s}

if [ "$(id -u)" -ne 0 ]; then
    echo "setup-veth.sh: needs root (ip link); try: sudo $0 $*" >&2
    exit 1
fi

if ip link show dev "$master" >/dev/null 2>&1; then
    # An existing interface of that name that is not this pair is someone else's: leave it.
    if ! ip -details link show dev "$master" | grep -qw veth ||
       ! ip link show dev "$drives" >/dev/null 2>&1; then
        echo "setup-veth.sh: $master exists and is not one end of a veth pair with $drives;" \
             "not touching it" >&2
        exit 1
    fi
else
    ip link add dev "$master" type veth peer name "$drives"
fi

for dev in "$master" "$drives"; do
    if [ -w "/proc/sys/net/ipv6/conf/$dev/disable_ipv6" ]; then
        echo 1 > "/proc/sys/net/ipv6/conf/$dev/disable_ipv6"
    fi
    ip link set dev "$dev" multicast off
    ip link set dev "$dev" up
done
echo "$master <-> $drives: up (controller on $master, drives on $drives)"
