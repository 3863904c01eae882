#!/usr/bin/env bash
# System packages for roboseek-ms on Debian 12 (bookworm) or Debian 13 (trixie).
#  - Vulkan loader + Mesa lavapipe (SAPIEN needs Mesa >= 24.3: Debian 13's default,
#    Debian 12's bookworm-backports)
#  - libusb-1.0-0 for open3d, libgl1/libegl1/libgomp1 for open3d and coacd
# Idempotent: re-running changes nothing once everything is in place.
set -euo pipefail

SUDO=""
if [ "$(id -u)" != "0" ]; then
  if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
    echo "setup: need root (or sudo) to install system packages" >&2; exit 1; fi
fi

PKGS="libvulkan1 mesa-vulkan-drivers libusb-1.0-0 libgl1 libegl1 libgomp1 libglib2.0-0 make git"
# a Python without venv/ensurepip (Debian's own python3) needs python3-venv
if ! python3 -c "import ensurepip, venv" >/dev/null 2>&1; then PKGS="$PKGS python3-venv python3-pip"; fi

if [ ! -r /etc/debian_version ]; then
  echo "setup: not a Debian system; install yourself: a Vulkan loader, Mesa >= 24.3 lavapipe, libusb-1.0" >&2
  exit 0
fi
DEB_MAJOR="$(cut -d. -f1 /etc/debian_version)"
. /etc/os-release || true
CODENAME="${VERSION_CODENAME:-}"

mesa_ok() {
  # prints nothing, returns 0 when mesa-vulkan-drivers >= 24.3 is installed
  local v
  v="$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)"
  [ -n "$v" ] && dpkg --compare-versions "$v" ge 24.3
}

all_installed() {
  for p in $PKGS; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || return 1
  done
  mesa_ok
}

if all_installed; then
  echo "setup: system packages present (mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers))"
  exit 0
fi

export DEBIAN_FRONTEND=noninteractive
if [ "$DEB_MAJOR" = "12" ] || [ "$CODENAME" = "bookworm" ]; then
  # Add bookworm-backports from the same mirror this machine already uses.
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    MIRROR="$(grep -rhs '^URIs:' /etc/apt/sources.list.d/*.sources 2>/dev/null | awk '{print $2}' | grep -v security | head -n1 || true)"
    if [ -z "$MIRROR" ]; then
      MIRROR="$(grep -hs '^deb ' /etc/apt/sources.list 2>/dev/null | awk '{print $2}' | grep -v security | head -n1 || true)"
    fi
    if [ -z "$MIRROR" ]; then
      echo "setup: cannot find the Debian mirror in /etc/apt; add bookworm-backports by hand" >&2; exit 1
    fi
    printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
      "$MIRROR" | $SUDO tee /etc/apt/sources.list.d/roboseek-backports.sources >/dev/null
  fi
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 libegl-mesa0 libgl1-mesa-dri libglx-mesa0 >/dev/null
  $SUDO apt-get install -y -qq $PKGS >/dev/null
else
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq $PKGS >/dev/null
fi

if ! mesa_ok; then
  echo "setup: mesa-vulkan-drivers is $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || echo missing); SAPIEN needs >= 24.3" >&2
  exit 1
fi
echo "setup: system packages installed (mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers))"
