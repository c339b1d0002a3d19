#!/usr/bin/env bash
# Installs what dpcr_ros needs on a fresh Debian machine: Debian's libusb-1.0-0 (open3d loads it) and a virtual
# environment in .venv with the pinned Python packages of requirements-dev.txt (the runtime of requirements.txt, the
# extras and the test tools), plus dpcr_ros itself (editable).
# Idempotent: a second run with unchanged requirements does nothing. Source it (it activates the venv) or run it.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
python="${PYTHON:-python3.11}"
command -v "$python" >/dev/null 2>&1 || python=python3

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "[bootstrap] installing Debian package libusb-1.0-0 (needed by open3d)"
  sudo_cmd=""; [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq && $sudo_cmd apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

stamp="$venv/.dpcr_ros-$(cat "$root/requirements.txt" "$root/requirements-dev.txt" "$root/setup.py" | sha1sum | cut -c1-12)"
if [ ! -f "$stamp" ]; then
  echo "[bootstrap] creating $venv with the pinned packages of requirements-dev.txt (first run: a few minutes)"
  [ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip 'setuptools<80' wheel
  "$venv/bin/python" -m pip install -q -r "$root/requirements-dev.txt"
  "$venv/bin/python" -m pip install -q --no-deps --no-build-isolation -e "$root"
  rm -f "$venv"/.dpcr_ros-*
  touch "$stamp"
fi

# shellcheck disable=SC1091
source "$venv/bin/activate"
# ament_index_python needs a prefix; the venv is a valid one (ROS.md).
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
