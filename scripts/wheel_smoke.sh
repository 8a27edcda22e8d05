#!/usr/bin/env bash
# The release as a pip user gets it: build the wheel and sdist (twine check), install the wheel (not
# editable) into a fresh venv, then, from a folder outside the repository, train with a packaged preset
# (`simvla-preset libero`) made offline and tiny by overrides, and evaluate the checkpoint with lerobot-eval.
# Fails on a warning of ours in the install or a traceback in the logs (but LeRobot's own torchcodec block).
# Usage: bash scripts/wheel_smoke.sh [work dir]   (.ci/run runs it; about 4 min, most of it pip copying torch)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
WORK=$(realpath -m "${1:-$(mktemp -d)}")
BUILD_PY=${BUILD_PY:-.venv/bin/python}  # any venv with `build` and `twine` (the [test] extra has them)
mkdir -p "$WORK"
fail() { echo "wheel smoke: $*" >&2; exit 1; }

rm -rf "$WORK/dist"
"$BUILD_PY" -m build --sdist --wheel --outdir "$WORK/dist" . >"$WORK/build.log" 2>&1 || { cat "$WORK/build.log"; fail "build failed"; }
! grep -qi "deprecat" "$WORK/build.log" || { grep -i -A3 deprecat "$WORK/build.log"; fail "the build warns (above)"; }
"$BUILD_PY" -m twine check --strict "$WORK"/dist/* || fail "twine check"
WHEEL=$(ls "$WORK"/dist/lerobot_policy_simvla-*.whl)
# the presets (configs/ of the repository) once, inside the package (no `grep -q` after a pipe: under
# pipefail the writer's SIGPIPE would decide the result)
LIBERO=$(unzip -Z1 "$WHEEL" | grep "simvla_libero\.json$" || true)
[ "$LIBERO" = "lerobot_policy_simvla/configs/simvla_libero.json" ] || fail "the wheel's libero preset is '$LIBERO'"

rm -rf "$WORK/venv"
source scripts/find_python312.sh
PY=$(find_python312) || exit 1
"$PY" -m venv "$WORK/venv"
"$WORK/venv/bin/python" -m pip install -q "$WHEEL" >"$WORK/install.log" 2>&1 || { cat "$WORK/install.log"; fail "pip install"; }
if grep -v "^WARNING: Location" "$WORK/install.log" | grep . >/dev/null; then cat "$WORK/install.log"; fail "the install printed the above"; fi
BIN=$WORK/venv/bin

cd "$WORK"  # outside the repository: nothing of the clone is importable from here
export HF_HUB_OFFLINE=1 WANDB_MODE=disabled
"$BIN/python" -c "import lerobot_policy_simvla, sys; assert '$REPO' not in lerobot_policy_simvla.__file__, lerobot_policy_simvla.__file__"
"$BIN/simvla-tiny-vlm" vlm >/dev/null
"$BIN/python" - >dataset.log 2>&1 <<'EOF' || { cat dataset.log; fail "writing the tiny dataset"; }
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

img = {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channel"]}
features = {"observation.images.image": img, "observation.images.image2": dict(img),
            "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
            "action": {"dtype": "float32", "shape": (7,), "names": None}}
ds = LeRobotDataset.create(repo_id="local/tiny", fps=10, features=features, root="dataset", use_videos=False)
rng = np.random.default_rng(0)
for episode in range(2):
    for _ in range(12):
        frame = {k: rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for k in features if "images" in k}
        ds.add_frame(frame | {"observation.state": rng.normal(size=8).astype(np.float32),
                              "action": rng.uniform(-1, 1, 7).astype(np.float32), "task": "pick up the bowl"})
    ds.save_episode()
ds.finalize()
EOF
PRESET=$("$BIN/simvla-preset" libero)
[[ $PRESET == "$WORK/venv/"* ]] || fail "simvla-preset libero gives $PRESET, not the installed file"
"$BIN/lerobot-train" --config_path="$PRESET" \
  --dataset.repo_id=local/tiny --dataset.root=dataset --dataset.image_transforms.enable=false \
  --policy.vlm_model_name=vlm --policy.load_vlm_weights=false --policy.image_size=64 \
  --policy.head_hidden_size=32 --policy.head_depth=2 --policy.head_num_heads=4 --policy.device=cpu \
  --steps=2 --batch_size=2 --save_freq=2 --num_workers=0 --log_freq=1 --output_dir=train >train.log 2>&1 \
  || { tail -50 train.log; fail "lerobot-train"; }
"$BIN/lerobot-eval" --policy.path=train/checkpoints/last/pretrained_model --env.type=dataset_replay \
  --env.repo_id=local/tiny --env.root=dataset --env.episodes="[1]" --eval.n_episodes=1 --eval.batch_size=1 --output_dir=eval \
  >eval.log 2>&1 || { tail -50 eval.log; fail "lerobot-eval"; }
for log in train.log eval.log; do  # LeRobot's own torchcodec block (no FFmpeg here) left out: lerobot_versions.md
  perl -0pe "s/[^\n]*Could not load libtorchcodec.*?Falling back to 'pyav' as a default decoder\.//sg" "$log" \
    >"$log.ours"
  ! grep -q "Traceback\|Likely causes" "$log.ours" || { grep -B2 -A20 "Traceback\|Likely causes" "$log.ours"; fail "$log"; }
done
grep -q "step:2 " train.log || fail "train.log has no step 2"
"$BIN/python" -c "import json; n = json.load(open('eval/eval_info.json'))['overall']['n_episodes']; assert n == 1, n"
echo "wheel smoke ok: $(basename "$WHEEL") installed in a fresh venv, preset train + eval from $WORK"
