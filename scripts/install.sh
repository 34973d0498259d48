#!/usr/bin/env bash
# Install idnrefine and everything it needs on a bare Debian/Ubuntu machine, as root or as a
# normal user: `bash scripts/install.sh` (from anywhere). Everything goes into a virtual
# environment, `.venv` in the checkout (created or reused), or the active one where $VIRTUAL_ENV
# is set, so it also works where the system Python is "externally managed" (PEP 668).
#
# torch, the first that applies:
#   a. a torch >= 2.1 that the environment can already import is kept (your CUDA build, say);
#   b. torch==2.13.0 (what CI tests) from local wheels only: `pip install --no-index`, which
#      reads pip's find-links (pip.conf, PIP_FIND_LINKS); no network;
#   c. no NVIDIA GPU (no nvidia-smi, or it fails): the CPU build from the PyTorch CPU index;
#   d. the default package registry (on Linux x86_64 the CUDA build: ~3 GB with its libraries).
# IDNREFINE_TORCH=skip leaves torch alone (pip installs one as a dependency only if there is
# none); any other value is passed to `pip install` instead of a–d, e.g.
#   IDNREFINE_TORCH="torch==2.13.0 --index-url https://download.pytorch.org/whl/cuXYZ"
# IDNREFINE_PYTHON names the interpreter that creates .venv (default python3; >= 3.10).
set -euo pipefail
cd "$(dirname "$0")/.."

TORCH_PIN="torch==2.13.0"
CPU_INDEX="https://download.pytorch.org/whl/cpu"
EXTRAS="test,distributed"
PYTHON="${IDNREFINE_PYTHON:-python3}"

say() { echo "install.sh: $*"; }
die() { echo "install.sh: error: $*" >&2; exit 1; }

# apt, as root or through sudo
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO="sudo"
can_apt() { command -v apt-get >/dev/null 2>&1 && { [ -z "$SUDO" ] || command -v sudo >/dev/null 2>&1; }; }
APT_UPDATED=""
apt_install() {
  can_apt || return 1
  if [ -z "$APT_UPDATED" ]; then
    $SUDO env DEBIAN_FRONTEND=noninteractive apt-get update -qq || return 1
    APT_UPDATED=1
  fi
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends --no-upgrade "$@" >/dev/null
}

# 1. the virtual environment
if [ -n "${VIRTUAL_ENV:-}" ]; then
  ENV_DIR="$VIRTUAL_ENV"
  ENV_NAME="$VIRTUAL_ENV"
  "$ENV_DIR/bin/python" -m pip --version >/dev/null 2>&1 ||
    die "VIRTUAL_ENV=$VIRTUAL_ENV has no working bin/python with pip (deactivate it to use .venv)"
else
  ENV_DIR="$PWD/.venv"
  ENV_NAME=".venv"
  if ! "$ENV_DIR/bin/python" -m pip --version >/dev/null 2>&1; then
    command -v "$PYTHON" >/dev/null 2>&1 ||
      die "$PYTHON not found: install Python >= 3.10 (Debian/Ubuntu: apt-get install python3 python3-venv)"
    "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' ||
      die "idnrefine needs Python >= 3.10, $PYTHON is $("$PYTHON" -V 2>&1); set IDNREFINE_PYTHON=python3.X"
    make_venv() { "$PYTHON" -m venv --clear "$ENV_DIR" >/dev/null 2>&1 && "$ENV_DIR/bin/python" -m pip --version >/dev/null 2>&1; }
    if ! make_venv; then
      # Debian/Ubuntu ship venv's pip bootstrap (ensurepip) separately, in python3-venv
      PYVER="$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
      can_apt || die "'$PYTHON -m venv' does not work here: install python3-venv (as root: apt-get install python3-venv), then rerun"
      say "'$PYTHON -m venv' does not work: installing python3-venv with apt"
      { apt_install python3-venv && make_venv; } || { apt_install "python$PYVER-venv" && make_venv; } ||
        die "'$PYTHON -m venv' still does not work: install python3-venv or python$PYVER-venv (apt-get install python3-venv), then rerun"
    fi
    say "created the virtual environment .venv ($("$ENV_DIR/bin/python" -V 2>&1))"
  fi
fi
PY="$ENV_DIR/bin/python"
PIP=("$PY" -m pip --disable-pip-version-check)

# 2. libusb: open3d (TSDF fusion) links against it
LDCONFIG="$(PATH="$PATH:/sbin:/usr/sbin" command -v ldconfig || true)"
if command -v apt-get >/dev/null 2>&1 && ! { [ -n "$LDCONFIG" ] && "$LDCONFIG" -p 2>/dev/null | grep libusb-1.0 >/dev/null; }; then
  apt_install libusb-1.0-0 ||
    echo "install.sh: warning: could not install libusb-1.0-0 with apt (as root: apt-get install libusb-1.0-0); 'idnrefine fuse' (open3d) needs it" >&2
fi

# 3. torch (see the top of this file)
torch_ok() {
  "$PY" -c 'import re, sys, torch; v = re.match(r"(\d+)\.(\d+)", torch.__version__); sys.exit(not (v and (int(v[1]), int(v[2])) >= (2, 1)))' >/dev/null 2>&1
}
has_nvidia_gpu() { command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; }
OUT=""
case "${IDNREFINE_TORCH:-}" in
  skip)
    if torch_ok; then TORCH_FROM="kept (IDNREFINE_TORCH=skip)"; else TORCH_FROM="installed by pip as a dependency (IDNREFINE_TORCH=skip)"; fi ;;
  "")
    if torch_ok; then
      TORCH_FROM="already in $ENV_NAME, kept"
    # --no-deps: torch's own small dependencies come from the registry with the package below
    elif "${PIP[@]}" install -q --no-index --no-deps "$TORCH_PIN" >/dev/null 2>&1; then
      TORCH_FROM="from a local wheel (pip --no-index)"
    elif ! has_nvidia_gpu && {
      say "no local wheel of $TORCH_PIN and no NVIDIA GPU: trying the CPU build from $CPU_INDEX"
      OUT="$("${PIP[@]}" install -q --no-deps --timeout 15 --retries 1 --index-url "$CPU_INDEX" "$TORCH_PIN" 2>&1)"
    }; then
      TORCH_FROM="from the PyTorch CPU index"
    else
      if has_nvidia_gpu; then
        say "NVIDIA GPU found: $TORCH_PIN from the default package registry (CUDA build)"
      else
        WHY="$(grep -m1 -oE "(Failed to establish a new connection|timed out|SSLError|ProxyError)[^'\"]*|^ERROR: .*" <<<"$OUT" | head -n1 || true)"
        say "the PyTorch CPU index failed (${WHY:-pip failed}); $TORCH_PIN from the default package registry instead (on Linux x86_64 the CUDA build, ~3 GB)"
      fi
      "${PIP[@]}" install -q "$TORCH_PIN"
      TORCH_FROM="from the default package registry"
    fi ;;
  *)
    read -r -a TORCH_ARGS <<<"$IDNREFINE_TORCH"
    say "pip install $IDNREFINE_TORCH (IDNREFINE_TORCH)"
    "${PIP[@]}" install -q "${TORCH_ARGS[@]}"
    TORCH_FROM="from IDNREFINE_TORCH" ;;
esac

# 4. the package, editable, with the extras that the tests and --scheduler need
say "installing idnrefine[$EXTRAS] and its dependencies into $ENV_NAME"
"${PIP[@]}" install -q -e ".[$EXTRAS]"

"$PY" -c 'import sys, torch; c = torch.version.cuda; print("install.sh: torch %s (%s build), %s" % (torch.__version__, "CUDA " + c if c else "CPU", sys.argv[1]))' "$TORCH_FROM"
if [ "$ENV_NAME" = ".venv" ]; then
  say "done: run .venv/bin/idnrefine, or activate the environment first: . .venv/bin/activate"
else
  say "done: idnrefine is installed in $ENV_NAME"
fi
