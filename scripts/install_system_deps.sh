#!/usr/bin/env bash
# Installs the Debian libraries the Python imports need on a bare machine, only when missing:
# libusb (pyrealsense2), hidapi (pyspacemouse), EGL/Mesa (offscreen MuJoCo), g++ (firmware tests).
set -euo pipefail
need=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
have_lib 'libhidapi-hidraw.so.0' || need+=(libhidapi-hidraw0)
have_lib 'libEGL.so.1' || need+=(libegl1)
have_lib 'libEGL_mesa.so.0' || need+=(libegl-mesa0 libgl1-mesa-dri)
have_lib 'libGL.so.1' || need+=(libgl1)
have_lib 'libOpenGL.so.0' || need+=(libopengl0)
command -v g++ >/dev/null || need+=(g++)
if [ ${#need[@]} -eq 0 ]; then
  echo "system libraries: all present"
  exit 0
fi
echo "system libraries missing: ${need[*]}"
if ! command -v apt-get >/dev/null; then
  echo "no apt-get here: install ${need[*]} with your package manager, then re-run make install" >&2
  exit 1
fi
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
