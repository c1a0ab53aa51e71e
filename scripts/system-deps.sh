#!/usr/bin/env bash
# System packages the Python wheels need but do not ship: open3d links libusb-1.0.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null; then
  echo "open3d needs libusb-1.0 (Debian: apt-get install libusb-1.0-0); install it and re-run" >&2
  exit 1
fi
echo "installing libusb-1.0-0 for open3d"
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
