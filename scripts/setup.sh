#!/usr/bin/env bash
# Creates or reuses .venv and installs the project with what it needs, system package included.
# Sourced by scripts/test and scripts/demo; safe to run again (a stamp skips a repeated install).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${SCENECOMPLETE_VENV:-$repo/.venv}"
python="${PYTHON:-python3.11}"
command -v "$python" >/dev/null 2>&1 || python=python3

# Open3D's import needs libusb; Debian ships it as libusb-1.0-0.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "[setup] installing the system package libusb-1.0-0 (needed by Open3D)" >&2
  sudo_cmd=""; [ "$(id -u)" = 0 ] || sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq >/dev/null
  $sudo_cmd apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if [ ! -x "$venv/bin/python" ]; then
  echo "[setup] creating $venv" >&2
  "$python" -m venv "$venv"
fi

# Reinstall only when the dependency list or the pinned versions changed.
stamp="$venv/.scenecomplete-installed"
want="$(cat "$repo/pyproject.toml" "$repo/constraints.txt" | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing scenecomplete and its dependencies into $venv (a few minutes the first time)" >&2
  "$venv/bin/python" -m pip install -q --upgrade pip >/dev/null
  # torch first, exactly pinned: a looser request can pull a multi-GB CUDA build.
  "$venv/bin/python" -m pip install -q "torch==2.13.0"
  # Exactly the versions CI tested (constraints.txt), not whatever is newest today.
  "$venv/bin/python" -m pip install -q -e "$repo[dev,dask,foundation,simulation]" -c "$repo/constraints.txt"
  echo "$want" > "$stamp"
fi
export PATH="$venv/bin:$PATH"
