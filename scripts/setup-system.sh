#!/usr/bin/env bash
# Install the system packages SAPIEN needs: a Vulkan driver it accepts (Mesa >= 24 lavapipe).
# Idempotent: exits at once when a suitable driver is already installed.
# Usage: scripts/setup-system.sh [--with-browser]
set -euo pipefail

want_browser=0
[[ "${1:-}" == "--with-browser" ]] && want_browser=1

mesa_major() {
  dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^([0-9]+:)?([0-9]+).*/\2/'
}

need_mesa=1
major=$(mesa_major || true)
[[ -n "$major" && "$major" -ge 24 ]] && dpkg-query -W libvulkan1 >/dev/null 2>&1 && need_mesa=0
need_browser=0
(( want_browser )) && ! command -v chromium >/dev/null 2>&1 && need_browser=1
(( need_mesa || need_browser )) || exit 0

SUDO=""
if [[ $(id -u) -ne 0 ]]; then
  command -v sudo >/dev/null 2>&1 || { echo "setup-system: need root (or sudo) to install system packages" >&2; exit 1; }
  SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
if (( need_mesa )) && [[ "$codename" == "bookworm" ]]; then
  list=/etc/apt/sources.list.d/bookworm-backports.list
  [[ -f $list ]] || echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee "$list" >/dev/null
fi
echo "setup-system: installing system packages (one-time)..." >&2
$SUDO apt-get update -qq
if (( need_mesa )); then
  if [[ "$codename" == "bookworm" ]]; then
    $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
fi
(( need_browser )) && $SUDO apt-get install -y -qq chromium >/dev/null
major=$(mesa_major)
[[ "$major" -ge 24 ]] || { echo "setup-system: Mesa $major installed; SAPIEN needs Mesa >= 24" >&2; exit 1; }
echo "setup-system: Mesa $major lavapipe ready" >&2
