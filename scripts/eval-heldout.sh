#!/usr/bin/env bash
# Held-out place recognition: simulates cities the training recipe never sees (seeds from 1000
# on) and evaluates weights on each with the recognition issue's protocol: database = session 1,
# queries = every 10th scan of session 2, a query is right when its nearest reference is within
# 10 m (planar), with Scan Context on the same queries. Prints a Markdown table: Recall@1 per
# city and weights (in brackets: Recall@1 on reverse revisits, AUC), and the mean; then Recall@1
# of all cities' queries by the revisit's direction (same or reverse) and how far each is from
# its nearest true reference (same lane, the next lane, farther), from the evaluations'
# queries.csv.
# With LOOP_CLOSURE (the default), each weights also runs loop closure within session 1 of each
# city (`overlapd eval` with its defaults: overlap ground truth, the 100 most recent frames
# excluded). Last, a table of the recognition issue's targets: for each weights, on how many
# cities each holds (Recall@1 >= Scan Context's, >= 0.90, >= random:7's + 0.15 when random:7 is
# one of the columns, on reverse revisits >= 0.80, loop closure AUC >= 0.90), and the cities where
# all of them do.
# Usage: scripts/eval-heldout.sh OUT_DIR [LABEL=]WEIGHTS...
#   WEIGHTS: a checkpoint file or random:SEED; LABEL names its column [the file name].
#
# Settings through the environment (defaults in brackets):
#   CITIES [2001 2002 2003 2004 2005]  held-out city seeds, 1000 or more
#   FRAMES [800]  STEP [2]             frames per session and metres between them
#   SENSOR [kitti64]                   kitti64, haomo32 or a TOML profile: the sensor the cities
#                                      are simulated with and the weights are evaluated for (the
#                                      training recipe's SENSOR)
#   LOOP_CLOSURE [1]                   1: also loop closure within session 1; 0: not
#   OVERLAPD                           the overlapd binary [target/release/overlapd, built if missing]
# Simulations and evaluations are kept in OUT_DIR and reused by a rerun with the same weights
# (a weights file changed since its evaluation is evaluated again).
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 OUT_DIR [LABEL=]WEIGHTS..." >&2
  exit 2
fi
out="$1"
shift
. "$(dirname "$0")/lib.sh"
bin="$(overlapd_bin)"
cities="${CITIES:-2001 2002 2003 2004 2005}"
frames="${FRAMES:-800}"
step="${STEP:-2}"
sensor="${SENSOR:-kitti64}"
loop_closure="${LOOP_CLOSURE:-1}"
if ! [[ "$frames" =~ ^[0-9]+$ ]] || [ "$frames" -eq 0 ]; then
  echo "FRAMES: $frames is not a positive whole number of frames" >&2
  exit 2
fi
if ! awk -v m="$step" 'BEGIN { exit !(m ~ /^[0-9]*\.?[0-9]+$/ && m > 0) }'; then
  echo "STEP: $step is not a positive number of metres" >&2
  exit 2
fi
case "$loop_closure" in
  0 | 1) ;;
  *)
    echo "LOOP_CLOSURE: $loop_closure is not 1 (also loop closure within session 1) or 0" >&2
    exit 2
    ;;
esac
# the simulations' and evaluations' folders say the sensor (none for kitti64), as the recipe's
tag="$(sensor_tag "$sensor")" || exit 2
for c in $cities; do
  if ! [ "$c" -ge 1000 ] 2>/dev/null; then
    echo "CITIES: $c is not a held-out seed (seeds below 1000 are the training recipe's)" >&2
    exit 2
  fi
done
labels=()
weights=()
for arg in "$@"; do
  case "$arg" in
    *=*) label="${arg%%=*}" w="${arg#*=}" ;;
    *) label="$(basename "$arg")" w="$arg" ;;
  esac
  label="${label%.safetensors}"
  if [[ "$w" != random:* ]] && [ ! -f "$w" ]; then
    echo "$w: no such weights file" >&2
    exit 2
  fi
  for l in "${labels[@]}"; do
    if [ "$l" = "$label" ]; then
      echo "$arg: the label $label is given twice (name columns with LABEL=WEIGHTS)" >&2
      exit 2
    fi
  done
  labels+=("$label")
  weights+=("$w")
done
mkdir -p "$out"
for c in $cities; do
  for s in 1 2; do
    simulate_cached "$bin" "$c" "$s" "$frames" "$step" "$out/city$c-s$s$tag" --sensor "$sensor" >/dev/null
  done
done
# kept: whether REPORT_DIR holds an evaluation of WEIGHTS (the same weights, and for a file, not
# changed since)
kept() { # REPORT_DIR WEIGHTS
  python3 -c 'import json, sys; sys.exit(json.load(open(sys.argv[1]))["weights"] != sys.argv[2])' \
    "$1/report.json" "$2" 2>/dev/null && { [[ "$2" == random:* ]] || [ ! "$2" -nt "$1/report.json" ]; }
}
for i in "${!labels[@]}"; do
  for c in $cities; do
    report="$out/eval/${labels[$i]}/city$c$tag"
    w="${weights[$i]}"
    if ! kept "$report" "$w"; then
      echo "== ${labels[$i]} on city $c" >&2
      "$bin" eval --weights "$w" --sensor "$sensor" "$out/city$c-s1$tag" --query-seq "$out/city$c-s2$tag" \
        --distance-threshold 10 --baseline scan-context --out "$report" >&2
    fi
    if [ "$loop_closure" = 1 ] && ! kept "$report-loop" "$w"; then
      echo "== ${labels[$i]} on city $c: loop closure within session 1" >&2
      "$bin" eval --weights "$w" --sensor "$sensor" "$out/city$c-s1$tag" --out "$report-loop" >&2
    fi
  done
done
python3 - "$out" "$cities" "$tag" "$loop_closure" "${#labels[@]}" "${labels[@]}" "${weights[@]}" <<'PY'
import functools, json, os, sys
out, cities, tag, loop_closure, n_labels = sys.argv[1], sys.argv[2].split(), sys.argv[3], sys.argv[4] == "1", int(sys.argv[5])
labels, weights = sys.argv[6 : 6 + n_labels], sys.argv[6 + n_labels :]
@functools.lru_cache(maxsize=None)  # the targets' table asks for each report several times
def report(label, c, what=""):
    return json.load(open(os.path.join(out, "eval", label, "city" + c + tag + what, "report.json")))
cell = lambda r: "%.3f (%s, %.3f)" % (
    r["recall_at_1"],
    "-" if not r["by_direction"]["reverse_queries"] else "%.3f" % r["by_direction"]["recall_at_1_reverse"],
    r["auc"],
)
print("| city (same / reverse queries) | Scan Context | " + " | ".join(labels) + " |")
print("| --- " * (len(labels) + 2) + "|")
sums = {l: [0.0, 0.0, 0.0, 0] for l in labels}
sc = 0.0
for c in cities:
    first = report(labels[0], c)
    d = first["by_direction"]
    row = ["%s (%d / %d)" % (c, d["same_direction_queries"], d["reverse_queries"]), "%.3f" % first["baseline"]["recall_at_1"]]
    sc += first["baseline"]["recall_at_1"]
    for l in labels:
        r = report(l, c)
        row.append(cell(r))
        s = sums[l]
        s[0] += r["recall_at_1"]
        s[1] += r["auc"]
        if r["by_direction"]["reverse_queries"]:
            s[2] += r["by_direction"]["recall_at_1_reverse"]
            s[3] += 1
    print("| " + " | ".join(row) + " |")
n = len(cities)
means = ["%.3f (%s, %.3f)" % (s[0] / n, "%.3f" % (s[2] / s[3]) if s[3] else "-", s[1] / n) for s in sums.values()]
print("| mean | %.3f | " % (sc / n) + " | ".join(means) + " |")

# where the queries fail: Recall@1 of all cities' queries together, by the direction of the
# revisit (the heading of the nearest true reference: same, or reverse) and how far each query is
# from that reference (the lanes are 3.5 m apart), from each evaluation's queries.csv
import csv
bins = [
    ("%s, %s" % (d, lane), d, lo, hi)
    for d in ("same", "reverse")
    for lane, lo, hi in (("same lane, < 2 m", 0, 2), ("next lane, 2-5 m", 2, 5), ("farther, 5-10 m", 5, 10))
]
def rows(label):
    got = []
    for c in cities:
        p = os.path.join(out, "eval", label, "city" + c + tag, "queries.csv")
        if not os.path.exists(p):
            return None  # an evaluation kept from before eval wrote queries.csv
        got += [r for r in csv.DictReader(open(p)) if r["direction"]]
    return got
def cells(rs, method):
    out_ = []
    for _, d, lo, hi in bins:
        b = [r for r in rs if r["direction"] == d and lo <= float(r["nearest_reference_m"]) < hi]
        out_.append("%.3f (%d)" % (sum(r[method + "_correct"] == "true" for r in b) / len(b), len(b)) if b else "-")
    return out_
table = [(l, rows(l)) for l in labels]
table = [(l, rs) for l, rs in table if rs is not None]
if table:
    print()
    print("| Recall@1 by the nearest true reference (queries) | " + " | ".join(b[0] for b in bins) + " |")
    print("| --- " * (len(bins) + 1) + "|")
    print("| Scan Context | " + " | ".join(cells(table[0][1], "scan_context")) + " |")
    for l, rs in table:
        print("| %s | " % l + " | ".join(cells(rs, "model")) + " |")

if loop_closure:
    print()
    print("| loop closure within session 1 (queries) | " + " | ".join(labels) + " |")
    print("| --- " * (len(labels) + 1) + "|")
    for c in cities:
        rs = [report(l, c, "-loop") for l in labels]
        row = ["%s (%d)" % (c, rs[0]["num_queries"])] + ["AUC %.3f, Recall@1 %.3f" % (r["auc"], r["recall_at_1"]) for r in rs]
        print("| " + " | ".join(row) + " |")

# the recognition issue's targets, city by city: how many cities meet each (of those where it
# applies: a city without reverse revisits has no reverse Recall@1), and where all of them hold
random7 = next((l for l, w in zip(labels, weights) if w == "random:7"), None)
targets = [
    ("Recall@1 >= Scan Context", lambda l, c: report(l, c)["recall_at_1"] >= report(l, c)["baseline"]["recall_at_1"]),
    ("Recall@1 >= 0.90", lambda l, c: report(l, c)["recall_at_1"] >= 0.90),
]
if random7:
    targets.append(("Recall@1 >= random:7 + 0.15", lambda l, c: report(l, c)["recall_at_1"] >= report(random7, c)["recall_at_1"] + 0.15))
def reverse(l, c):
    d = report(l, c)["by_direction"]
    return None if not d["reverse_queries"] else d["recall_at_1_reverse"] >= 0.80
targets.append(("reverse Recall@1 >= 0.80", reverse))
if loop_closure:
    targets.append(("loop closure AUC >= 0.90", lambda l, c: report(l, c, "-loop")["auc"] >= 0.90))
print()
print("| targets held, of the cities | " + " | ".join(t[0] for t in targets) + " | cities meeting all |")
print("| --- " * (len(targets) + 2) + "|")
for l in labels:
    held = [[t[1](l, c) for c in cities] for t in targets]
    counts = ["%d / %d" % (sum(h is True for h in hs), sum(h is not None for h in hs)) for hs in held]
    every = [c for i, c in enumerate(cities) if all(hs[i] is not False for hs in held)]
    print("| %s | " % l + " | ".join(counts) + " | %s |" % (" ".join(every) or "none"))
if not random7:
    print()
    print("(give random:7 as one of the weights for the target Recall@1 >= random:7 + 0.15)")
PY
