#!/usr/bin/env bash
# Loop closures of a fleet map: ingests both sessions of held-out cities (each city's frame
# 100 km east of the last, so a closure across cities is visibly wrong) into one map of a fresh
# server, runs `overlapd closures`, and checks every closure against the two places' stored
# poses (within 0.5 m and 1 degree; wrong beyond 2 m or 5 degrees). A session missing from SIM_DIR
# is simulated there first (`overlapd simulate --seed C --session S --frames 800 --step 2`), and
# with KEEP_SCANS=0 the scans it simulated are deleted once they are ingested (a kitti64 session of
# 800 scans is 1.4 GB). A rerun skips the sessions it has ingested and reuses the server's data
# directory; a session interrupted mid-ingest is ingested again, which skips the stored scans.
# Usage: scripts/fleet-closures.sh SIM_DIR OUT_DIR
#   CITIES [2001 ... 2010]  PORTS [50061 8091]  KEEP_SCANS [1]
#   needs python3 with numpy for the check
set -euo pipefail
sim=$1 out=$2
cities=${CITIES:-"2001 2002 2003 2004 2005 2006 2007 2008 2009 2010"}
read -r grpc http <<< "${PORTS:-50061 8091}"
O=${OVERLAPD:-overlapd}
mkdir -p "$out/logs"
$O serve --grpc-listen 127.0.0.1:$grpc --http-listen 127.0.0.1:$http --data-dir "$out/data" > "$out/logs/serve.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null' EXIT
for _ in $(seq 50); do curl -sf localhost:$http/healthz > /dev/null && break; sleep 0.2; done
i=0
for c in $cities; do
  for s in 1 2; do
    done_mark="$out/logs/ingest-$c-s$s.done"
    if [ ! -f "$done_mark" ]; then
      if [ ! -d "$sim/city$c-s$s/velodyne" ]; then
        rm -rf "$sim/city$c-s$s.partial"
        $O simulate --seed "$c" --session "$s" --frames 800 --step 2 --out "$sim/city$c-s$s.partial" > "$out/logs/simulate-$c-s$s.log" 2>&1
        rm -rf "$sim/city$c-s$s" && mv "$sim/city$c-s$s.partial" "$sim/city$c-s$s"
      fi
      $O ingest --server http://127.0.0.1:$grpc --map fleet --session city$c-s$s \
        --drive-to-map "1,0,0,$((i * 100000)), 0,1,0,0, 0,0,1,0, 0,0,0,1" "$sim/city$c-s$s" > "$out/logs/ingest-$c-s$s.log"
      touch "$done_mark"
      if [ -f "$out/logs/simulate-$c-s$s.log" ] && [ "${KEEP_SCANS:-1}" = 0 ]; then rm -rf "$sim/city$c-s$s/velodyne"; fi
    fi
    echo "city$c-s$s: $(tail -1 "$out/logs/ingest-$c-s$s.log" | cut -d';' -f1)"
  done
  i=$((i + 1))
done
start=$(date +%s.%N)
# CLOSURE_ARGS, e.g. "--min-support 0": every verified registration, each with its support
$O closures --server http://127.0.0.1:$grpc --map fleet ${CLOSURE_ARGS:-} > "$out/closures.json"
echo "closures wall $(echo "$(date +%s.%N) - $start" | bc) s; the server's split:"
grep "closures map=" "$out/logs/serve.log" | tail -1 | sed 's/.*closures map/map/'
python3 - "$out/closures.json" "http://127.0.0.1:$http/v1/maps/fleet/places" <<'PY'
import json, math, sys, urllib.request
import numpy as np
poses, sess, cur = {}, {}, 0
while True:
    page = json.load(urllib.request.urlopen(f"{sys.argv[2]}?limit=1000&cursor={cur}"))
    for p in page["places"]:
        poses[p["id"]] = np.array(p["pose"]).reshape(4, 4)
        sess[p["id"]] = p["session"]
    cur = page["next_cursor"]
    if cur == 0:
        break
c = json.load(open(sys.argv[1]))
n = len(c["closures"])
within = wrong = between = across = 0
terr, errs = [], []
for e in c["closures"]:
    a, b = e["from"], e["to"]
    d = np.linalg.inv(np.linalg.inv(poses[a]) @ poses[b]) @ np.array(e["relative_pose"]).reshape(4, 4)
    t = float(np.linalg.norm(d[:3, 3]))
    r = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(d[:3, :3]) - 1) / 2))))
    terr.append(t)
    errs.append((t, r))
    within += t <= 0.5 and r <= 1
    wrong += t > 2 or r > 5
    if sess[a].split("-")[0] != sess[b].split("-")[0]:
        across += 1
    elif sess[a] != sess[b]:
        between += 1
    if t > 0.5 or r > 1:
        print(f"  off: {sess[a]} #{a} -> {sess[b]} #{b}: {t:.2f} m, {r:.2f} deg, fitness {e['fitness']:.3f}, rmse {e['rmse']:.3f}")
print(f"{len(poses)} places, {c['registered']} pairs registered, {n} closures ({between} between a city's sessions, "
      f"{across} across cities); within 0.5 m and 1 degree {within} ({within / max(n, 1):.5f}), wrong {wrong}, "
      f"median translation error {1000 * float(np.median(terr)) if terr else 0:.1f} mm; "
      f"{c.get('unsupported', 0)} verified registrations without support left out")
sup = [e.get("support", 1) for e in c["closures"]]
if any(s == 0 for s in sup):
    ok = [t <= 0.5 and r <= 1 for t, r in errs]
    kept = [o for o, s in zip(ok, sup) if s >= 1]
    print(f"with support 1 or more: {len(kept)} closures, within 0.5 m and 1 degree {sum(kept)}; "
          f"without: {len(sup) - len(kept)}, of which within {sum(ok) - sum(kept)}")
PY
