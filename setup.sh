#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian machine with Python 3.11: system packages, .venv, the project.
#   bash setup.sh          runtime only
#   bash setup.sh --dev    plus what the tests need (pytest, ruff, Chromium for the browser test)
set -euo pipefail
cd "$(dirname "$0")"

dev=0
[[ "${1:-}" == "--dev" ]] && dev=1

# System libraries: open3d's import needs libusb and libgomp.
packages=(libusb-1.0-0 libgomp1)
# The browser test (tests/test_app_browser.py): Debian's Chromium, driven by Playwright, and a font.
if ((dev)); then packages+=(chromium fonts-liberation); fi
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  sudo_cmd=()
  [[ $(id -u) -ne 0 ]] && sudo_cmd=(sudo)
  "${sudo_cmd[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq "${missing[@]}" >/dev/null
fi

python=${PYTHON:-python3.11}
command -v "$python" >/dev/null || python=python3
[[ -x .venv/bin/python ]] || "$python" -m venv .venv
# torch==2.13.0 is pinned in pyproject.toml: pip takes the CPU build that lies on disk.
# pip's warnings about this machine's unused local index folders are noise; real errors still show.
pip_install() { .venv/bin/python -m pip install -q "$@" 2> >(grep -v '^WARNING: Location' >&2); }
if ((dev)); then
  pip_install -e '.[dev]'
else
  pip_install -e .
fi
.venv/bin/python -c "import b23d, torch, open3d" || { echo "setup.sh: the installed environment does not import" >&2; exit 1; }
