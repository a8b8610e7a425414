#!/usr/bin/env bash
# Installs the system libraries that headless MuJoCo rendering needs (EGL via Mesa, and OSMesa as a
# fallback) and Chromium with its WebDriver for the report's browser test. Idempotent: installs
# nothing when everything is already there. Run as root on Debian or
# Ubuntu; elsewhere it only says what to install.
set -euo pipefail

packages=(libegl1 libgl1-mesa-dri libosmesa6 libglfw3 chromium chromium-driver)

missing=()
if command -v dpkg-query >/dev/null 2>&1; then
    for p in "${packages[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
    done
else
    echo "setup_system: not a Debian-like system; install EGL/Mesa (libEGL, Mesa DRI drivers) or OSMesa" \
         "with your package manager for headless MuJoCo rendering." >&2
    exit 0
fi

if [ ${#missing[@]} -eq 0 ]; then
    echo "setup_system: rendering libraries and Chromium present (${packages[*]})"
    exit 0
fi

if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "setup_system: missing ${missing[*]}; as root run: apt-get install -y ${missing[*]}" >&2
    exit 0
fi

echo "setup_system: installing ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}"
