#!/usr/bin/env bash
# An offline install bundle for a fresh CUDA machine that has torch and transformers but not the rest (the
# device machine of /work/.library/device: python3 with torch 2.11 and transformers 5.17, no lerobot, no
# registry). Wheels for CPython 3.12 manylinux x86_64, each named, fetched with --no-deps:
#   wheels/  lerobot 0.6.1, draccus, datasets, gymnasium, num2words, av, and what they import that such a
#            machine lacks (dill, multiprocess, termcolor, mergedeep, toml, farama-notifications, docopt,
#            defusedxml), plus this package built as a wheel (LeRobot finds the plugin by its dist-info);
#   compat/  transformers 5.5 and its tokenizers 0.22, installed only where the machine's transformers is
#            outside this package's range (>=5.4,<5.6);
#   main/    LeRobot main's wheel (from ../shared/lerobot_main, if there) for gpu_check.sh's FSDP2 stage,
#            installed into a folder of its own (LEROBOT_MAIN_PATH);
#   install.sh  `pip install --no-index --no-deps` of all that into a target folder.
# The versions are those of the venv here (.venv), which the test suite runs on. The stages build their tiny
# models, datasets and VLM configs offline from code (lerobot_policy_simvla.tools.offline_vlm,
# benchmarks/common.py, tests/conftest.py), which travels with the repo: no fixture is bundled.
#
#   bash scripts/gpu_bundle.sh [out_dir]        # default build/gpu_bundle (ignored by git: /build/)
#
# A GPU session then calls the device tool's run with carry=["build/gpu_bundle"] and a command that begins
#   bash build/gpu_bundle/install.sh /tmp/site && export PYTHONPATH=/tmp/site PATH=/tmp/site/bin:$PATH \
#       LEROBOT_MAIN_PATH=/tmp/site/lerobot_main PYTHON=python3 || exit; \
#   bash scripts/gpu_check.sh --pack $OUT/gpu_check.tgz /tmp/gpu_check
# (the device tool returns at most 8 files from $OUT: the .tgz holds every stage's log and json).
# Everything that travels (the repo's files and the bundle) must stay under 64 MiB: the size is printed.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-build/gpu_bundle}
PY=${PYTHON:-.venv/bin/python}
MAIN_WHEELS=../shared/lerobot_main
# The packages, at the venv's versions; $PY must have them (scripts/install.sh).
WHEELS=(lerobot draccus datasets gymnasium num2words av dill multiprocess termcolor mergedeep toml
    farama-notifications defusedxml)
COMPAT=(transformers tokenizers)
PLATFORMS=(--platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64)

pinned() {  # NAME... -> NAME==VERSION of each, as installed for $PY
    "$PY" -c 'import sys, importlib.metadata as md; print(*(f"{n}=={md.version(n)}" for n in sys.argv[1:]))' "$@"
}
download() {  # DIR NAME==VERSION...: binary wheels for CPython 3.12 on manylinux x86_64, no dependencies
    local dir=$1; shift
    "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        "${PLATFORMS[@]}" -d "$dir" "$@"
}

rm -rf "$OUT" && mkdir -p "$OUT/wheels" "$OUT/compat" "$OUT/main" || exit 1
echo "== wheels into $OUT"
download "$OUT/wheels" $(pinned "${WHEELS[@]}") || exit 1
# docopt (num2words' one need) is published as a source archive only: build its wheel here.
"$PY" -m pip wheel -q --no-deps -w "$OUT/wheels" "$(pinned docopt)" || exit 1
download "$OUT/compat" $(pinned "${COMPAT[@]}") || exit 1
if ls "$MAIN_WHEELS"/lerobot-*.whl >/dev/null 2>&1; then
    cp "$MAIN_WHEELS"/lerobot-*.whl "$OUT/main/"
else
    echo "note: no LeRobot main wheel in $MAIN_WHEELS: the FSDP2 stage will skip"
fi

echo "== this package as a wheel (from the working tree's files)"
SRC=$(mktemp -d)
git ls-files -co --exclude-standard pyproject.toml README.md lerobot_policy_simvla | grep -v '/tests/' \
    | while read -r f; do mkdir -p "$SRC/$(dirname "$f")" && cp "$f" "$SRC/$f"; done
"$PY" -m pip wheel -q --no-deps --no-build-isolation -w "$OUT/wheels" "$SRC" || exit 1
rm -rf "$SRC"

cat >"$OUT/install.sh" <<'EOF'
#!/usr/bin/env bash
# bash install.sh [TARGET]: every wheel here into TARGET (default /tmp/site) with pip, offline, no deps.
# Then: export PYTHONPATH=TARGET PATH=TARGET/bin:$PATH LEROBOT_MAIN_PATH=TARGET/lerobot_main
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
TARGET=${1:-/tmp/site}
PY=${PYTHON:-python3}
pip_install() { "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$@"; }
pip_install "$TARGET" "$HERE"/wheels/*.whl
# exits 0 (true) when the machine's own transformers is outside this package's range
if "$PY" -c 'import sys, transformers as t; from packaging.version import Version as V
sys.exit(V("5.4") <= V(V(t.__version__).base_version) < V("5.6"))'; then
    echo "transformers outside >=5.4,<5.6 here: installing $(cd "$HERE/compat" && ls)"
    pip_install "$TARGET" "$HERE"/compat/*.whl
fi
if ls "$HERE"/main/*.whl >/dev/null 2>&1; then pip_install "$TARGET/lerobot_main" "$HERE"/main/*.whl; fi
echo "installed into $TARGET"
EOF
chmod +x "$OUT/install.sh"

BUNDLE=$(du -sb "$OUT" | cut -f1)
TREE=$(git ls-files -co --exclude-standard -z | xargs -0 du -cb 2>/dev/null | tail -n 1 | cut -f1)
LIMIT=$((64 * 1024 * 1024))
echo "== $OUT:"
(cd "$OUT" && ls -l wheels compat main | awk 'NF > 5 {printf "  %9d  %s\n", $5, $NF} NF == 1 {print}')
echo "bundle $((BUNDLE / 1024)) KiB ($(echo "scale=1; $BUNDLE / 1048576" | bc) MiB); with the repo's files" \
    "$(echo "scale=1; ($BUNDLE + $TREE) / 1048576" | bc) MiB of the 64 MiB that may travel"
[ "$((BUNDLE + TREE))" -le "$LIMIT" ] || { echo "too large to travel" >&2; exit 1; }
