#!/usr/bin/env bash
# One set-up command for uppnet: the system library open3d needs, then the package with its
# training/export and test extras, into the Python environment that is active.
#   bash setup.sh            # everything (runtime + training/export + tests)
#   bash setup.sh runtime    # the torch-free runtime only
set -euo pipefail
cd "$(dirname "$0")"

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "setup: installing libusb-1.0-0 (open3d needs it)"
    SUDO=""
    [ "$(id -u)" = 0 ] || SUDO="sudo"
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

PY=${PYTHON:-python}
case "${1:-all}" in
    runtime) "$PY" -m pip install -q -e ".[dev]" ;;
    all) "$PY" -m pip install -q -e ".[train,bench,dev]" ;;
    *) echo "setup: unknown target '$1' (use: all, runtime)" >&2; exit 2 ;;
esac
"$PY" -c "import uppnet_runtime, open3d, onnxruntime; print('setup: ok, uppnet_runtime', uppnet_runtime.__version__)"
