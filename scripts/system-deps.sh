#!/usr/bin/env bash
# System packages the Python wheels need but do not ship: open3d links libusb-1.0, and the console's
# browser tests (tests/console) drive Debian's chromium through playwright (no browser download).
set -euo pipefail
missing=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  missing+=(libusb-1.0-0)
fi
if [ ! -x /usr/bin/chromium ]; then
  missing+=(chromium)
fi
if [ "${#missing[@]}" -eq 0 ]; then
  exit 0
fi
if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null; then
  echo "missing system packages: ${missing[*]} (Debian: apt-get install ${missing[*]}); install them and re-run" >&2
  exit 1
fi
echo "installing ${missing[*]}"
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
