#!/usr/bin/env bash
# One set-up command for uppnet, into the Python environment that is active.
#   bash setup.sh            # everything: runtime + simulator + training/export + benchmarks + plots + Ray + tests
#   bash setup.sh runtime    # the lean, torch-free and open3d-free runtime (uppnet-infer) + tests
set -euo pipefail
cd "$(dirname "$0")"

PY=${PYTHON:-python}
case "${1:-all}" in
    runtime)
        "$PY" -m pip install -q -e ".[dev]"
        "$PY" -c "import uppnet_runtime, onnxruntime; print('setup: ok (runtime), uppnet_runtime', uppnet_runtime.__version__)"
        ;;
    all)
        # open3d (the simulator and the classical baselines) needs Debian's libusb-1.0-0.
        if ! ldconfig -p 2>/dev/null | grep 'libusb-1.0.so.0' >/dev/null; then  # no grep -q: SIGPIPE + pipefail
            echo "setup: installing libusb-1.0-0 (open3d needs it)"
            SUDO=""
            [ "$(id -u)" = 0 ] || SUDO="sudo"
            $SUDO apt-get update -qq
            $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
        fi
        "$PY" -m pip install -q -e ".[train,sim,bench,plot,ray,dev]"
        "$PY" -c "import uppnet_runtime, open3d, onnxruntime, ray; print('setup: ok, uppnet_runtime', uppnet_runtime.__version__)"
        ;;
    *) echo "setup: unknown target '$1' (use: all, runtime)" >&2; exit 2 ;;
esac
