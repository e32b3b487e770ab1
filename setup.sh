#!/usr/bin/env bash
# One-step set-up on a fresh Debian machine: Debian packages Open3D needs, a virtual env, the project.
# Safe to run again; it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")"
missing=()
# chromium + chromium-driver: the browser test of the HTML report (tests skip with a reason without them)
for pkg in libusb-1.0-0 libvulkan1 mesa-vulkan-drivers chromium chromium-driver; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  if ! { $SUDO apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q "${missing[@]}" >/dev/null; }; then
    echo "setup: could not install ${missing[*]}; the tests that need them will skip" >&2
  fi
fi
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  python3 -m venv .venv
fi
# Reinstall only when the dependency lists change (not for tool settings in pyproject.toml).
deps=$(sed -n -e '/^dependencies = \[/,/^\]/p' -e '/^\[project.optional-dependencies\]/,/^$/p' pyproject.toml)
stamp=.venv/.installed-$(printf '%s' "$deps" | sha1sum | cut -c1-12)
if [ ! -f "$stamp" ]; then
  echo "setup: installing Python packages (torch CPU wheel pinned in pyproject.toml)"
  .venv/bin/pip install -q --upgrade pip
  .venv/bin/pip install -q -e ".[test]"
  touch "$stamp"
fi
