#!/usr/bin/env bash
# Held-out place recognition: simulates cities the training recipe never sees (seeds from 1000
# on) and evaluates weights on each with the recognition issue's protocol: database = session 1,
# queries = every 10th scan of session 2, a query is right when its nearest reference is within
# 10 m (planar), with Scan Context on the same queries. Prints a Markdown table: Recall@1 per
# city and weights (in brackets: Recall@1 on reverse revisits, AUC), and the mean; then Recall@1
# of all cities' queries by the revisit's direction (same or reverse) and how far each is from
# its nearest true reference (same lane, the next lane, farther), from the evaluations'
# queries.csv.
# Usage: scripts/eval-heldout.sh OUT_DIR [LABEL=]WEIGHTS...
#   WEIGHTS: a checkpoint file or random:SEED; LABEL names its column [the file name].
#
# Settings through the environment (defaults in brackets):
#   CITIES [2001 2002 2003 2004 2005]  held-out city seeds, 1000 or more
#   FRAMES [800]  STEP [2]             frames per session and metres between them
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
    simulate_cached "$bin" "$c" "$s" "$frames" "$step" "$out/city$c-s$s" >/dev/null
  done
done
for i in "${!labels[@]}"; do
  for c in $cities; do
    report="$out/eval/${labels[$i]}/city$c"
    # a kept evaluation is reused only for the same weights, and not if the file changed since
    w="${weights[$i]}"
    if ! python3 -c 'import json, sys; sys.exit(json.load(open(sys.argv[1]))["weights"] != sys.argv[2])' \
      "$report/report.json" "$w" 2>/dev/null || { [[ "$w" != random:* ]] && [ "$w" -nt "$report/report.json" ]; }; then
      echo "== ${labels[$i]} on city $c" >&2
      "$bin" eval --weights "${weights[$i]}" "$out/city$c-s1" --query-seq "$out/city$c-s2" \
        --distance-threshold 10 --baseline scan-context --out "$report" >&2
    fi
  done
done
python3 - "$out" "$cities" "${labels[@]}" <<'PY'
import json, os, sys
out, cities, labels = sys.argv[1], sys.argv[2].split(), sys.argv[3:]
def report(label, c):
    return json.load(open(os.path.join(out, "eval", label, "city" + c, "report.json")))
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
        p = os.path.join(out, "eval", label, "city" + c, "queries.csv")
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
PY
