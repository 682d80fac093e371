#!/usr/bin/env bash
# One short, prepared GPU check (issue 16, part 5): the paper nets fp32/fp16, the paper preset's training,
# GPC at the paper's scale and the live pipeline with the paper nets, in one run (`weaksight bench gpu`).
#
#   bench/gpu.sh [--device cuda|cpu] [--quick] [--json PATH] [--check]
#
# Run from anywhere; it works in the repository root. The interpreter is $PYTHON, else the first of
# .venv/bin/python and python3 that imports torch (a GPU image's python3 usually holds a CUDA build). A GPU
# machine may have no package registry: whatever of the project's dependencies its python lacks is carried
# as wheels in $WHEELS (a folder of .whl files), installed with --no-index into a scratch folder first.
# --check only says whether everything is there (the interpreter, torch, the device, every module the bench
# imports) and exits 0 or 1; tests/test_bench_gpu.py runs it, and the whole bench with --device cpu --quick.
set -euo pipefail
cd "$(dirname "$0")/.."

device=cuda
quick=()
check=0
json=runs/bench-gpu.json
while [ $# -gt 0 ]; do
  case "$1" in
    --device) device=$2; shift 2 ;;
    --quick) quick=(--quick); shift ;;
    --check) check=1; shift ;;
    --json) json=$2; shift 2 ;;
    *) echo "gpu.sh: unknown argument '$1' (--device cuda|cpu, --quick, --json PATH, --check)" >&2; exit 2 ;;
  esac
done

py=${PYTHON:-}
if [ -z "$py" ]; then
  for c in .venv/bin/python python3; do
    if command -v "$c" >/dev/null 2>&1 && "$c" -c "import torch" >/dev/null 2>&1; then py=$c; break; fi
  done
fi
if [ -z "$py" ]; then
  echo "gpu.sh: no python with torch found (set PYTHON=/path/to/python)" >&2
  exit 1
fi

if [ -n "${WHEELS:-}" ]; then
  site=${WHEELS_TARGET:-/tmp/weaksight-site}
  "$py" -m pip install -q --no-index --no-deps --no-compile --upgrade --target "$site" "$WHEELS"/*.whl
  export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export OPENBLAS_NUM_THREADS=1

# every third-party module the gpu bench and the services it starts import (pyproject's dependencies)
"$py" - "$device" <<'EOF'
import importlib, sys
device = sys.argv[1]
mods = ["torch", "zenoh", "numpy", "cv2", "msgpack", "pydantic", "typer", "rich", "scipy", "sklearn",
        "psutil", "cryptography", "numba", "open3d"]
missing = []
for m in mods:
    try:
        importlib.import_module(m)
    except Exception as e:  # an import that fails for any reason is as good as missing
        missing.append(f"{m} ({type(e).__name__}: {e})"[:160])
import torch
cuda = torch.cuda.is_available()
print(f"gpu.sh: python {sys.version.split()[0]} at {sys.executable}, torch {torch.__version__}, "
      f"CUDA {'yes: ' + torch.cuda.get_device_name(0) if cuda else 'no'}")
if device.startswith("cuda") and not cuda:
    print(f"gpu.sh: --device {device} but this torch sees no CUDA device", file=sys.stderr)
    sys.exit(1)
if missing:
    print("gpu.sh: missing modules (carry their wheels in WHEELS=dir):\n  " + "\n  ".join(missing), file=sys.stderr)
    sys.exit(1)
try:
    importlib.import_module("bench.gpu")
except Exception as e:
    print(f"gpu.sh: bench.gpu does not import: {type(e).__name__}: {e}", file=sys.stderr)
    sys.exit(1)
print("gpu.sh: ready")
EOF
if [ "$check" = 1 ]; then exit 0; fi

mkdir -p "$(dirname "$json")"
exec "$py" -m weaksight.cli bench gpu --device "$device" ${quick[@]+"${quick[@]}"} --json "$json"
