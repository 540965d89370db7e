#!/usr/bin/env bash
# Debian packages that dlrecon needs, installed only when missing:
# libraries that the Python wheels load (Open3D: libGL, libX11, libgomp, libusb), and Chromium, the headless
# browser in which the tests open the report's 3D view (tests/test_report_viewer.py skips without it).
set -euo pipefail
need=()
ldconfig -p | grep -q 'libGL.so.1' || need+=(libgl1)
ldconfig -p | grep -q 'libX11.so.6' || need+=(libx11-6)
ldconfig -p | grep -q 'libgomp.so.1' || need+=(libgomp1)
ldconfig -p | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
optional=()
command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || optional+=(chromium)
if [ "$(id -u)" -ne 0 ]; then
  if [ ${#need[@]} -gt 0 ]; then
    echo "missing system libraries: ${need[*]} (install them with apt-get as root)" >&2; exit 1
  fi
  if [ ${#optional[@]} -gt 0 ]; then
    echo "optional: ${optional[*]} is not installed (the report viewer's browser test will be skipped)" >&2
  fi
  exit 0
fi
need+=("${optional[@]}")
if [ ${#need[@]} -gt 0 ]; then
  echo "installing Debian packages: ${need[*]}"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${need[@]}"
else
  echo "system packages present"
fi
