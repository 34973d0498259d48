#!/usr/bin/env bash
# Install idnrefine and everything it needs on a bare Debian/Ubuntu machine (run from the repo).
# torch is pinned to the CPU build that CI uses; pyproject.toml only asks for a range, so users
# with a CUDA build of torch keep theirs (run the last pip line alone).
set -euo pipefail
cd "$(dirname "$0")/.."
SUDO=""
[ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && SUDO="sudo"
if command -v apt-get >/dev/null 2>&1 && ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  # open3d (TSDF fusion) links against libusb
  { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null; } || \
    echo "warning: could not install libusb-1.0-0 with apt; 'idnrefine fuse' (open3d) needs it" >&2
fi
python3 -m pip install -q --disable-pip-version-check torch==2.13.0
python3 -m pip install -q --disable-pip-version-check -e ".[test,distributed]"
