#!/usr/bin/env bash
# A Vulkan device for SAPIEN 3 / ManiSkill3 rendering (the `simpler_widowx` env, docs/simpler_env.md).
#
# With a GPU and its driver, the system's Vulkan driver is used: this script finds it and installs nothing.
# Without one (CI, a CPU-only machine) it unpacks Mesa 25's lavapipe (a CPU Vulkan driver) from Debian 12's
# bookworm-backports suite into a local folder: Debian 12's own lavapipe (Mesa 22) is too old for SAPIEN 3
# ("failed to find a rendering device"). System-wide it only apt-installs Debian 12's libvulkan1 and
# mesa-vulkan-drivers, for the libraries Mesa 25 links against; nothing from backports.
#
#   bash scripts/setup_vulkan.sh            # prints the exports; also writes them to .vulkan/env.sh
#   SIMVLA_VULKAN_DIR=/some/dir bash scripts/setup_vulkan.sh
#   SIMVLA_VULKAN_FORCE=1 bash scripts/setup_vulkan.sh   # install even if the system driver works
#
# lerobot_policy_simvla.envs.vulkan applies .vulkan/ (or $SIMVLA_VULKAN_DIR) by itself when it exists and
# VK_ICD_FILENAMES is not set, so `lerobot-eval --env.type=simpler_widowx` and the tests need no exports.
# Needs Debian 12 (bookworm) and root (or sudo) for apt-get; the mirror is the one in the machine's apt sources.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
VULKAN_DIR=$(realpath -m "${SIMVLA_VULKAN_DIR:-.vulkan}")
ROOT_DIR="$VULKAN_DIR/root"
LIB_DIR="$ROOT_DIR/usr/lib/x86_64-linux-gnu"
ICD_JSON="$VULKAN_DIR/lvp_icd.json"
ENV_FILE="$VULKAN_DIR/env.sh"
SUITE=bookworm-backports
PACKAGES=(mesa-vulkan-drivers libdrm2 libdrm-amdgpu1)

log() { echo "setup_vulkan: $*" >&2; }

# SAPIEN is the consumer, so ask it: 0 when it can open a rendering device with the current environment.
probe() {
  if "$PYTHON" -c 'import sapien' 2>/dev/null; then
    "$PYTHON" -c 'import sapien; sapien.render.RenderSystem()' >/dev/null 2>&1
  elif command -v vulkaninfo >/dev/null; then
    vulkaninfo --summary 2>/dev/null | grep -q deviceName
  else
    return 2
  fi
}

print_exports() {
  cat "$ENV_FILE"
  log "wrote $ENV_FILE (source it, or let lerobot_policy_simvla apply $VULKAN_DIR by itself)"
}

if [ -z "${SIMVLA_VULKAN_FORCE:-}" ] && [ -z "${VK_ICD_FILENAMES:-}" ] && probe; then
  log "a working Vulkan device exists (the system driver): nothing to install."
  exit 0
fi
if [ -f "$ICD_JSON" ] && [ -f "$ENV_FILE" ] && (set +u; . "$ENV_FILE"; probe); then
  log "the local lavapipe in $VULKAN_DIR works."
  print_exports
  exit 0
fi

. /etc/os-release
if [ "${VERSION_CODENAME:-}" != bookworm ] || [ "$(uname -m)" != x86_64 ]; then
  log "no working Vulkan device, and this script only knows Debian 12 (bookworm) on x86_64 (this is" \
    "${PRETTY_NAME:-unknown}, $(uname -m)). Install a Vulkan driver with Vulkan >= 1.3 (a GPU driver, or" \
    "Mesa >= 25 lavapipe) and rerun."
  exit 1
fi
SUDO=()
if [ "$(id -u)" != 0 ]; then
  command -v sudo >/dev/null || { log "apt-get needs root: rerun as root or install sudo."; exit 1; }
  SUDO=(sudo)
fi

# 1. Debian 12's own Vulkan loader and lavapipe: they pull in the libraries Mesa 25's lavapipe links
#    against (LLVM, X11/Wayland client libraries, ...). Nothing from backports is installed system-wide.
if ! dpkg -s libvulkan1 mesa-vulkan-drivers >/dev/null 2>&1; then
  log "installing Debian 12's libvulkan1 and mesa-vulkan-drivers (the base libraries)"
  "${SUDO[@]}" apt-get install -y -q --no-install-recommends libvulkan1 mesa-vulkan-drivers >&2 \
    || { "${SUDO[@]}" apt-get update -q >&2 \
      && "${SUDO[@]}" apt-get install -y -q --no-install-recommends libvulkan1 mesa-vulkan-drivers >&2; }
fi

# 2. A private apt configuration whose only source is the machine's own Debian mirror, suite bookworm-backports.
mirror_and_key() {
  local f
  # deb822 sources: the first stanza whose Suites has plain "bookworm"
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    awk '
      BEGIN { RS=""; FS="\n" }
      {
        uri=""; key=""; ok=0
        for (i = 1; i <= NF; i++) {
          if ($i ~ /^URIs:/) { split(substr($i, 6), u, " "); uri=u[1] }
          if ($i ~ /^Suites:/) { n=split(substr($i, 8), s, " "); for (j = 1; j <= n; j++) if (s[j] == "bookworm") ok=1 }
          if ($i ~ /^Signed-By:/) { key=substr($i, 11); gsub(/^ +| +$/, "", key) }
        }
        if (ok && uri != "") { print uri, key; exit }
      }' "$f"
  done
  # one-line sources: "deb [options] URI bookworm main ..."
  cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null \
    | awk '$1 == "deb" { sub(/\[[^]]*\] */, ""); if ($3 == "bookworm") { print $2; exit } }'
}
read -r MIRROR KEYRING < <(mirror_and_key | head -n 1) || true
if [ -z "${MIRROR:-}" ]; then
  log "found no 'bookworm' source in /etc/apt/sources.list{,.d}: cannot derive the Debian mirror."
  exit 1
fi
KEYRING=${KEYRING:-/usr/share/keyrings/debian-archive-keyring.gpg}
APT_DIR="$VULKAN_DIR/apt"
mkdir -p "$APT_DIR/lists/partial" "$APT_DIR/cache/archives/partial" "$APT_DIR/debs"
echo "deb [signed-by=$KEYRING] $MIRROR $SUITE main" >"$APT_DIR/sources.list"
APT_OPTS=(
  -o "Dir::Etc::SourceList=$APT_DIR/sources.list" -o Dir::Etc::SourceParts=/dev/null
  -o "Dir::State::Lists=$APT_DIR/lists" -o "Dir::Cache=$APT_DIR/cache" -o APT::Sandbox::User=root
)
log "fetching ${PACKAGES[*]} from $SUITE (mirror from the machine's apt sources)"
apt-get "${APT_OPTS[@]}" update -q >&2
(cd "$APT_DIR/debs" && rm -f ./*.deb && apt-get "${APT_OPTS[@]}" download -q "${PACKAGES[@]/%//$SUITE}" >&2)

# 3. Unpack (no install), and point an ICD manifest at the unpacked lavapipe.
rm -rf "$ROOT_DIR"
for deb in "$APT_DIR"/debs/*.deb; do dpkg-deb -x "$deb" "$ROOT_DIR"; done
rm -rf "$APT_DIR"  # only the download cache
LVP="$LIB_DIR/libvulkan_lvp.so"
[ -f "$LVP" ] || { log "the package has no $LVP"; exit 1; }
API=$(sed -n 's/.*"api_version": *"\([^"]*\)".*/\1/p' "$ROOT_DIR"/usr/share/vulkan/icd.d/lvp_icd*.json | head -n 1)
printf '{"file_format_version": "1.0.1", "ICD": {"library_path": "%s", "api_version": "%s"}}\n' \
  "$LVP" "${API:-1.4.305}" >"$ICD_JSON"
MISSING=$(LD_LIBRARY_PATH="$LIB_DIR" ldd "$LVP" | awk '/not found/ { print $1 }')
if [ -n "$MISSING" ]; then
  log "lavapipe needs libraries this machine lacks: $MISSING"
  exit 1
fi
cat >"$ENV_FILE" <<EOF
export VK_ICD_FILENAMES=$ICD_JSON
export LD_LIBRARY_PATH=$LIB_DIR\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}
EOF

# 4. Check it with SAPIEN (when installed): with both exports, and with VK_ICD_FILENAMES alone, which is
#    all lerobot_policy_simvla.envs.vulkan can set inside a running Python.
if (set +u; . "$ENV_FILE"; probe); then
  log "SAPIEN renders with the local lavapipe (Mesa's libvulkan_lvp.so, Vulkan ${API:-?})."
  if ! (unset LD_LIBRARY_PATH; export VK_ICD_FILENAMES="$ICD_JSON"; probe); then
    log "note: it needs LD_LIBRARY_PATH too here: source $ENV_FILE before starting Python."
  fi
else
  rc=$?
  if [ "$rc" = 2 ]; then
    log "installed; not checked (no SAPIEN in $PYTHON and no vulkaninfo)."
  else
    log "installed, but SAPIEN still finds no rendering device with $ENV_FILE."
    exit 1
  fi
fi
print_exports
