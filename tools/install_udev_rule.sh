#!/usr/bin/env bash
# Install hexbot's udev rule for FTDI USB-serial adapters (latency timer 1 ms), reload udev's
# rules and apply them to the adapters plugged in now. See docs/hardware.md, section 2.
set -euo pipefail

RULE_NAME=99-hexbot-ftdi.rules
SOURCE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/udev/$RULE_NAME"
RULES_DIR=/etc/udev/rules.d
TARGET="$RULES_DIR/$RULE_NAME"
TIMERS=/sys/bus/usb-serial/devices

usage() {
    cat <<EOF
usage: $(basename "$0") [--dry-run] [--help]

Installs $RULE_NAME into $RULES_DIR, so that every FTDI USB-serial adapter
(U2D2, USB2Dynamixel, ArbotiX FTDI cable) gets a latency timer of 1 ms when it appears, then
reloads udev's rules and triggers them for the usb-serial devices present now, and prints
each adapter's latency timer. Needs root (sudo). CDC-ACM adapters (USB2AX) have no latency timer.

  --dry-run   print what it would do, change nothing (no root needed)
  --help      this text
EOF
}

fail() { echo "$(basename "$0"): $*" >&2; exit 1; }

dry_run=0
for arg in "$@"; do
    case "$arg" in
        --dry-run) dry_run=1 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "$(basename "$0"): unknown option '$arg' (see --help)" >&2; exit 2 ;;
    esac
done

[[ -f "$SOURCE" ]] || fail "the rule $SOURCE is missing from this checkout"

if [[ -f "$TARGET" ]] && cmp -s "$SOURCE" "$TARGET"; then
    install_step="$TARGET is already installed and up to date: leave it"
    copy=0
else
    install_step="install $SOURCE as $TARGET (mode 0644)"
    copy=1
fi

if (( dry_run )); then
    echo "dry run, nothing changed; a real run (as root) would:"
    echo "  $install_step"
    echo "  udevadm control --reload-rules"
    echo "  udevadm trigger --action=add --subsystem-match=usb-serial && udevadm settle"
    echo "  print $TIMERS/*/latency_timer"
    command -v udevadm > /dev/null || echo "note: udevadm is not installed here, so a real run would stop before changing anything"
    exit 0
fi

(( EUID == 0 )) || fail "must run as root to write $RULES_DIR and reload udev: sudo $0 (or --dry-run to see what it would do)"
command -v udevadm > /dev/null || fail "udevadm not found (is udev installed and running?); nothing changed"

if (( copy )); then
    install -D -m 0644 "$SOURCE" "$TARGET"
    echo "installed $TARGET"
else
    echo "$TARGET is already installed and up to date"
fi
udevadm control --reload-rules || fail "udevadm control --reload-rules failed (is udevd running?); the rule is installed and applies from the next boot"
echo "reloaded udev's rules"
udevadm trigger --action=add --subsystem-match=usb-serial || fail "udevadm trigger failed; replug the adapter to apply the rule"
udevadm settle --timeout=10 || true
echo "triggered the rules for the usb-serial devices present"

found=0
for timer in "$TIMERS"/*/latency_timer; do
    [[ -e "$timer" ]] || continue
    found=1
    device=$(basename "$(dirname "$timer")")
    echo "  $device: latency timer $(cat "$timer") ms"
done
(( found )) || echo "no FTDI adapter is plugged in now: the rule applies when one appears"
