# Shared by the scripts in this folder: sourced, not run.

# The overlapd binary: $OVERLAPD, or this checkout's target/release/overlapd (built if missing).
overlapd_bin() {
  local here
  here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
  local bin="${OVERLAPD:-$here/target/release/overlapd}"
  if [ ! -x "$bin" ]; then
    (cd "$here" && cargo build --release) >&2
  fi
  echo "$bin"
}

# simulate_cached BIN SEED SESSION FRAMES STEP DIR [SIMULATE ARGS...]: `overlapd simulate` into
# DIR (with any further arguments), unless DIR already holds a finished simulation of FRAMES
# scans (so DIR's name should say what the further arguments are); prints DIR.
simulate_cached() {
  local bin="$1" seed="$2" session="$3" frames="$4" step="$5" dir="$6"
  shift 6
  if [ ! -f "$dir/simulation.json" ] || [ "$(ls "$dir/velodyne" | wc -l)" -ne "$frames" ]; then
    rm -rf "$dir"
    "$bin" simulate --seed "$seed" --session "$session" --frames "$frames" --step "$step" --out "$dir" "$@" >&2
  fi
  echo "$dir"
}
