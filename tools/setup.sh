#!/usr/bin/env bash
# Installs what tca needs on a fresh Debian machine; idempotent.
#   - Debian libraries the open3d wheel loads (libusb-1.0-0, libgl1, libegl1, libgomp1)
#   - iproute2 when `ip` is missing (network namespaces for tests/test_netns.py)
#   - openssl when missing (test certificates for tests/test_tls.py)
#   - .venv at the repo root with the pinned packages of requirements.lock
#   - tca itself, editable, so `.venv/bin/tca` is the command line
set -euo pipefail
cd "$(dirname "$0")/.."

# libusb..libgomp1: what the open3d wheel loads; chromium(-driver): the viewer's browser test;
# cmake pkg-config g++ valgrind: building the C/C++ examples against the C API (tools/capi.py)
# as a user would, and checking them (tests/test_capi.py, tests/test_cpp.py)
debs=(libusb-1.0-0 libgl1 libegl1 libgomp1 chromium chromium-driver cmake pkg-config g++ valgrind)
missing=()
for p in "${debs[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
# iproute2: `ip netns` and veth pairs for the multi-host tests (tests/test_netns.py, tools/netns.py);
# only when no `ip` is there at all (it lives in /usr/sbin, often not on a user's PATH)
command -v ip >/dev/null 2>&1 || [ -x /usr/sbin/ip ] || [ -x /sbin/ip ] || missing+=(iproute2)
# openssl: the command line tests/test_tls.py makes its throw-away CA and certificates with
command -v openssl >/dev/null 2>&1 || missing+=(openssl)
if [ ${#missing[@]} -gt 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv with $($PYTHON --version)"
    "$PYTHON" -m venv .venv
fi
echo "setup: installing pinned packages into .venv"
.venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.lock
.venv/bin/python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
touch .venv/.installed
echo "setup: done"
