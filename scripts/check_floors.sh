#!/usr/bin/env bash
# The lowest versions pyproject declares, installed in a fresh venv, against the fast unit tests.
# Usage: bash scripts/check_floors.sh          (venv: build/venv-floor, git-ignored; remade each run)
#   TORCH=2.9.0 TRANSFORMERS=5.5.0 VENV=build/venv-x bash scripts/check_floors.sh   other versions
#   ONNX=1 bash scripts/check_floors.sh    the onnx extra's floors (its torch, onnx, onnxruntime, onnxscript)
#                                          and tests/test_onnx.py besides
# torch, transformers: pyproject's `>=` floors; LeRobot 0.6.1 (ours and its own floor); torchvision: the release
# built for that torch; torchcodec: pip's pick (TORCHCODEC=... pins one; the fast tests decode no video). The
# torch wheel is PyPI's CUDA build (about 3 GB with its NVIDIA libraries; here ≈ 3-7 min in all, tests ≈ 1 min).
set -euo pipefail
cd "$(dirname "$0")/.."
floor() { grep -oP "\"$1>=\K[0-9.]+" pyproject.toml | head -1; }
onnx_floor() { grep -oP "^onnx = .*\"$1>=\K[0-9.]+" pyproject.toml; }
ONNX=${ONNX:-}
ONNX_PACKAGES=() ONNX_TESTS=()
if [ -n "$ONNX" ]; then
  ONNX_PACKAGES=("onnx==$(onnx_floor onnx)" "onnxruntime==$(onnx_floor onnxruntime)" "onnxscript==$(onnx_floor onnxscript)")
  ONNX_TESTS=(tests/test_onnx.py)
  TORCH=${TORCH:-$(onnx_floor torch).0}
fi
TORCH=${TORCH:-$(floor torch)}
TRANSFORMERS=${TRANSFORMERS:-$(floor transformers)}
MINOR=$(cut -d. -f2 <<<"$TORCH")
TORCHVISION=${TORCHVISION:-0.$((MINOR + 15))}    # torch 2.N pairs with torchvision 0.(N+15)
TORCHCODEC=${TORCHCODEC:-}                       # empty: let pip pick one LeRobot accepts
VENV=${VENV:-build/venv-floor}

source scripts/find_python312.sh
PY=$(find_python312) || exit 1
rm -rf "$VENV"
"$PY" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip install -q)
quiet_pip() { grep -v "^WARNING: Location" || true; }  # this machine's pip config names absent local indexes
"${PIP[@]}" --upgrade pip 2>&1 | quiet_pip
echo "installing torch==$TORCH torchvision==$TORCHVISION transformers==$TRANSFORMERS lerobot==0.6.1 into $VENV"
"${PIP[@]}" "torch==$TORCH" "torchvision==$TORCHVISION.*" "transformers==$TRANSFORMERS" \
  ${TORCHCODEC:+"torchcodec==$TORCHCODEC"} "lerobot[training,dataset,transformers-dep]==0.6.1" "${ONNX_PACKAGES[@]}" \
  "pytest>=8.1" "pytest-timeout>=2.4" 2>&1 | quiet_pip
PYTHONWARNINGS="ignore:Editable installation" "${PIP[@]}" --no-deps -e . 2>&1 | quiet_pip
"$VENV/bin/python" -m pip check
"$VENV/bin/python" -c "import importlib.metadata as m
print('installed:', ', '.join(f'{d} {m.version(d)}' for d in ('torch', 'torchvision', 'torchcodec', 'transformers', 'lerobot', 'accelerate')))"
[ -n "$ONNX" ] && "$VENV/bin/python" -c "import importlib.metadata as m
print('onnx extra:', ', '.join(f'{d} {m.version(d)}' for d in ('onnx', 'onnxruntime', 'onnxscript')))"
"$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/test_policy.py tests/test_errors.py \
  tests/test_paper_contract.py tests/test_flow_matching.py tests/test_action_head.py "${ONNX_TESTS[@]}"
