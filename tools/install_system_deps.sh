#!/usr/bin/env bash
# Debian libraries that the Python wheels load (Open3D: libGL, libX11, libgomp); installed only when missing.
set -euo pipefail
need=()
ldconfig -p | grep -q 'libGL.so.1' || need+=(libgl1)
ldconfig -p | grep -q 'libX11.so.6' || need+=(libx11-6)
ldconfig -p | grep -q 'libgomp.so.1' || need+=(libgomp1)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "missing system libraries: ${need[*]} (install them with apt-get as root)" >&2; exit 1
  fi
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}"
fi
