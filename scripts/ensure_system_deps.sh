#!/usr/bin/env bash
# Installs the system libraries the pinned packages need, when run as root and they are missing.
#   libusb-1.0-0: open3d and pyrealsense2 fail to import without libusb-1.0.so.0.
#   --browser: Debian chromium + chromium-driver for the browser tests.
set -euo pipefail

need=()
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  need+=(libusb-1.0-0)
fi
if [[ "${1:-}" == "--browser" ]]; then
  command -v chromium >/dev/null 2>&1 || need+=(chromium)
  command -v chromedriver >/dev/null 2>&1 || need+=(chromium-driver)
fi
[[ ${#need[@]} -eq 0 ]] && exit 0

if [[ "$(id -u)" -ne 0 ]]; then
  echo "kneenav setup: missing system packages: ${need[*]}." >&2
  echo "  Install them as root: sudo apt-get install -y --no-install-recommends ${need[*]}" >&2
  exit 1
fi
echo "kneenav setup: installing ${need[*]} (apt-get)"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null
apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
