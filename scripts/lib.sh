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

# sensor_tag SENSOR: what the folders of a sensor's simulations and evaluations end in: nothing
# for kitti64, -haomo32, or -NAME for a profile NAME.toml; fails, naming SENSOR, for anything else.
sensor_tag() {
  case "$1" in
    kitti64) echo "" ;;
    haomo32) echo "-haomo32" ;;
    *)
      if [ ! -f "$1" ]; then
        echo "SENSOR: $1 is not kitti64, haomo32 or a TOML file" >&2
        return 2
      fi
      local name="${1##*/}"
      echo "-${name%.*}"
      ;;
  esac
}

# simulate_cached BIN SEED SESSION FRAMES STEP DIR [SIMULATE ARGS...]: `overlapd simulate` into
# DIR (with any further arguments), unless DIR already holds a finished simulation of this seed,
# session, FRAMES scans and STEP metres (its simulation.json says so, and velodyne/ holds FRAMES
# files; DIR's name should say what the further arguments are); prints DIR.
simulate_cached() {
  local bin="$1" seed="$2" session="$3" frames="$4" step="$5" dir="$6"
  shift 6
  if ! simulation_matches "$dir" "$seed" "$session" "$frames" "$step"; then
    rm -rf "$dir"
    "$bin" simulate --seed "$seed" --session "$session" --frames "$frames" --step "$step" --out "$dir" "$@" >&2
  fi
  echo "$dir"
}

# simulation_matches DIR SEED SESSION FRAMES STEP: whether DIR is a finished simulation of these
simulation_matches() {
  [ -f "$1/simulation.json" ] && [ -d "$1/velodyne" ] && [ "$(ls "$1/velodyne" | wc -l)" -eq "$4" ] &&
    python3 - "$@" <<'PY'
import json, sys
d, seed, session, frames, step = sys.argv[1:]
try:
    s = json.load(open(d + "/simulation.json"))
    ok = (s["seed"], s["session"], s["frames"]) == (int(seed), int(session), int(frames)) and abs(s["step_m"] - float(step)) < 1e-9
except (OSError, ValueError, KeyError, TypeError):
    ok = False
sys.exit(0 if ok else 1)
PY
}
