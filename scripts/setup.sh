#!/usr/bin/env bash
# One-time set-up behind `make run` / `make test`: system packages, a .venv,
# torch (CPU wheel where there is no CUDA GPU), and the bvcf package.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

manual_steps() {
  cat >&2 <<'TXT'
bvcf needs, installed by hand on this system:
  - Python >= 3.10 with venv and pip
  - a Vulkan driver SAPIEN can render with: your GPU's Vulkan driver, or
    Mesa >= 24.3 lavapipe (package mesa-vulkan-drivers; on Debian 12 from
    bookworm-backports) and the Vulkan loader (libvulkan1)
  - for the browser tests: Chromium and ChromeDriver at /usr/bin/chromium
then run again: make test
TXT
  exit 1
}

have_gpu_vulkan() {
  command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1 && return 0
  ls /usr/share/vulkan/icd.d/nvidia_icd.json /etc/vulkan/icd.d/nvidia_icd.json >/dev/null 2>&1
}

lavapipe_ok() {
  local version
  version=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null) || return 1
  dpkg --compare-versions "$version" ge 24.3
}

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else return 1; fi; }

system_packages() {
  local wanted=()
  dpkg-query -W -f='${Status}' libvulkan1 2>/dev/null | grep -q "ok installed" || wanted+=(libvulkan1)
  [ -x /usr/bin/chromium ] || wanted+=(chromium)
  [ -x /usr/bin/chromedriver ] || wanted+=(chromium-driver)
  command -v g++ >/dev/null 2>&1 || wanted+=(g++)  # torch.compile's CPU backend (compiled inference)
  local need_mesa=0
  have_gpu_vulkan || lavapipe_ok || need_mesa=1
  [ ${#wanted[@]} -eq 0 ] && [ $need_mesa = 0 ] && return 0
  command -v apt-get >/dev/null 2>&1 || { echo "no apt-get on this system" >&2; manual_steps; }
  as_root true 2>/dev/null || { echo "installing system packages needs root or sudo" >&2; manual_steps; }
  export DEBIAN_FRONTEND=noninteractive
  as_root apt-get update -qq
  [ ${#wanted[@]} -gt 0 ] && as_root apt-get install -y -qq "${wanted[@]}"
  if [ $need_mesa = 1 ]; then
    . /etc/os-release
    if [ "${VERSION_CODENAME:-}" = bookworm ]; then
      echo "deb http://deb.debian.org/debian bookworm-backports main" | as_root tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
      as_root apt-get update -qq
      as_root apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers
    else
      as_root apt-get install -y -qq mesa-vulkan-drivers
    fi
    lavapipe_ok || { echo "Mesa lavapipe >= 24.3 could not be installed" >&2; manual_steps; }
  fi
}

python_env() {
  command -v "$PYTHON" >/dev/null || { echo "$PYTHON not found" >&2; manual_steps; }
  [ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV" || manual_steps
  local pip="$VENV/bin/python -m pip"
  if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
    if [ -n "${TORCH_SPEC:-}" ]; then
      $pip install "$TORCH_SPEC"
    elif have_gpu_vulkan; then
      $pip install torch  # PyPI's default Linux build is the CUDA one
    else
      # A CPU wheel lying in pip's find-links (as on our CI machines) wins;
      # otherwise PyTorch's CPU index. Never PyPI's CUDA build on a CPU machine.
      local local_wheel=""
      for dir in ${PIP_FIND_LINKS:-} /opt/wheels; do
        local_wheel=$(ls "$dir"/torch-*+cpu-*.whl 2>/dev/null | sort -V | tail -n 1) && [ -n "$local_wheel" ] && break
      done
      if [ -n "$local_wheel" ]; then
        $pip install "$local_wheel"
      else
        $pip install torch --index-url https://download.pytorch.org/whl/cpu
      fi
    fi
  fi
  # torch is already there, so the range in pyproject.toml installs nothing more.
  $pip install -e ".[all]"
}

system_packages
python_env
echo "bvcf set-up done"
