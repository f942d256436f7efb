#!/usr/bin/env bash
# The training recipe on simulated cities: simulates its training cities and a validation city,
# trains OverlapTransformer from random:7 with a batch loss (batch-hard triplet or
# multi-similarity), keeps its last weights (or the best-validated checkpoint, or a mean of
# checkpoints), and writes OUT_DIR/weights.safetensors and OUT_DIR/train.json.
# At most 75 minutes of wall time on a 2-core machine, everything included (the README has the
# figures). Usage: scripts/train-sim.sh OUT_DIR
#
# Settings can be overridden through the environment (defaults in brackets):
#   TRAIN_SEEDS [101 .. 140]  cities to train on (seeds below 1000; the checks use others; 101 ..
#                             110 until 2026-12-18, 101 .. 120 until 2026-12-21: more cities did
#                             better on held-out cities each time)
#   VAL_SEED [900]            the held-out validation city (session 1 the database, 2 the queries)
#   VAL_FRAMES [800]          frames per validation session
#   FRAMES [300]  STEP [4]    frames per training session and metres between them (600 and 2
#                             until 2026-12-21: the same routes' length, half the frames, so
#                             forty cities cost about what twenty did)
#   VAL_STEP [2]              metres between the validation city's frames: the held-out
#                             protocol's 2 m, whatever STEP the training cities take (STEP when
#                             VAL_SEED is a training city, whose sessions it then validates on)
#   SIM_JOBS [2]              simulations run at a time
#   SCANS [range-images]      range-images: the cities are written as their range images
#                             (`overlapd simulate --scans range-images`, velodyne/NNNNNN.npy,
#                             what the trainer makes of the points, a seventh of the disk);
#                             points: KITTI .bin (needed by LATERAL_SHIFT); each into its own
#                             folders (cityS-sK-range for range images)
#   SENSOR [kitti64]          the sensor profile the cities are scanned with and the network
#                             is trained for: kitti64, haomo32 or a TOML file (`overlapd
#                             simulate --sensor`); another than kitti64 simulates into its own
#                             folders (cityS-sK-NAME, NAME the file's stem)
#   BUDGET_MIN [75]           the whole recipe's wall-time budget, minutes
#   POS_RADIUS [10]           metres within which another scan is a positive
#   NEG_RADIUS [20]           metres beyond which another scan of the city is a negative (the
#                             trainer's --neg-radius; between POS_RADIUS and this, neither)
#   POSITIVE_GAP [80 m]       an anchor's paired positive is a revisit: another session's scan,
#                             or one at least this many frames away in its own (0: any); by
#                             default the frames of 80 m at STEP, rounded up (20 at STEP=4, 10
#                             at STEP=8; 20 frames whatever STEP until 2026-12-21)
#   VLAD_INIT [kmeans]        kmeans: NetVLAD clusters from k-means over the training images'
#                             features before the first step (the trainer's --vlad-init), which
#                             keeps the run from sitting at random:7's collapsed start; none:
#                             random:7's own (the recipe until 2026-12-18)
#   LR [1e-4]                 Adam's learning rate after the 100-step warm-up
#   SEED [1]                  the trainer's --seed (batches)
#   VAL_EVERY [300]           steps between validations on VAL_SEED, each with a checkpoint
#                             (about 20 s each; 150 until 2026-12-21)
#   WEIGHTS [last]            last: the run's last weights; best: the checkpoint with the best
#                             validation Recall@1 (one every VAL_EVERY steps, and the last); average:
#                             the mean of those at or after half the last step (`overlapd
#                             average`). The README has what each gave on held-out cities.
#   KEEP_COLUMNS [0.5]        each training image keeps a random subset of this fraction of its
#                             columns (the trainer's --keep-columns; whole images are validated):
#                             a step on half the columns costs 0.46 of a whole one, so the budget
#                             holds about twice the steps (1 until 2026-12-21)
#   KEEP_COLUMNS_UNTIL [0.8]  with KEEP_COLUMNS: subsample only for this fraction of the training
#                             time, then whole images (the trainer's --keep-columns-until; with
#                             LR_DECAY's default the whole images come with the cool-down; 1
#                             until 2026-12-21)
#   BATCH_PLACES [16]         places per batch (the trainer's --batch-places)
#   PLACE_VIEWS [2]           images per place in a batch, an anchor and its positives (the
#                             trainer's --place-views; a batch holds BATCH_PLACES x this many)
#   POSITIVE_MIN_DISTANCE [0] pair each anchor with a positive at least this far (metres) when it
#                             has one (the trainer's --positive-min-distance; 0: any)
#   LOSS [batch-hard]         batch-hard (the triplet over each anchor's hardest pair, margin 0.5)
#                             or multi-similarity (every mined pair of the batch; the trainer's
#                             defaults for its constants)
#   DISTANCE [euclidean]      batch-hard's margin on squared distances or on euclidean ones (the
#                             trainer's --distance; euclidean's gradient does not vanish at the
#                             collapsed start, which half-column images fell back to with squared
#                             ones; squared until 2026-12-21; LOSS=multi-similarity has none)
#   LATERAL_SHIFT [0]         train on views from beside the scans: this share of the images
#   LATERAL_SHIFT_PROBABILITY [0.5]  is its cloud seen from up to LATERAL_SHIFT metres to the
#                             left or right (the trainer's --lateral-shift; 0: scans as taken)
#   LANE_OFFSET [0]           metres: each training city gets a third sequence, session 1's
#                             route driven this far to its left (one lane over, or the other
#                             direction's near lane at 3.5) in session 3's world (its own
#                             parked and moving cars; `overlapd simulate --route-session 1
#                             --lane-offset`): every frame of session 1 then has a revisit from
#                             the next lane (0: sessions 1 and 2 only)
#   MEMORY [0]                a cross-batch memory of this many recent descriptors (the
#   MEMORY_FROM [200]         trainer's --memory), whose rows are extra negatives from step
#   MEMORY_MINING [semi-hard] MEMORY_FROM on: batch-hard takes each anchor's hardest from batch
#                             and memory, those farther than its positive (semi-hard) or any
#                             (hardest); multi-similarity mines and weighs them with the
#                             batch's (0: none; the README has what each did)
#   LR_DECAY [linear]         none, linear or cosine: the learning rate falls to 0 by the end
#                             of the budget (the trainer's --lr-decay; none until 2026-12-21)
#   LR_DECAY_FROM [0.8]       with LR_DECAY: the rate holds until this fraction of the training
#                             time, then falls (the trainer's --lr-decay-from: a cool-down over
#                             the last fifth; 0: it falls over the whole run; with LR_DECAY=none
#                             its default is 0)
#   PRECISION [auto]          the products' arithmetic in training (the trainer's --precision):
#                             bf16 (bf16 operands, f32 sums: 1.35x the steps of f32 in the
#                             budget on an AVX512-BF16 CPU), f32 (the reference's), or auto:
#                             bf16 where the CPU has AVX512-BF16, else f32 (the trainer's
#                             --precision auto, which checks what bf16 needs; the recipe until
#                             2026-12-20 was f32 everywhere; the README has what each gave)
#   EPOCHS [40]  EPOCH_STEPS [375]  at most this many epochs of this many steps (the budget
#                             ends every run here first; small values make a smoke test)
#   OVERLAPD                  the overlapd binary [target/release/overlapd, built if missing]
set -euo pipefail
if [ $# -ne 1 ]; then
  echo "usage: $0 OUT_DIR" >&2
  exit 2
fi
out="$1"
start=$(date +%s)
. "$(dirname "$0")/lib.sh"
bin="$(overlapd_bin)"
seeds="${TRAIN_SEEDS:-$(seq -s ' ' 101 140)}"
val_seed="${VAL_SEED:-900}"
val_frames="${VAL_FRAMES:-800}"
val_every="${VAL_EVERY:-300}"
epochs="${EPOCHS:-40}"
epoch_steps="${EPOCH_STEPS:-375}"
frames="${FRAMES:-300}"
step="${STEP:-4}"
sensor="${SENSOR:-kitti64}"
sim_jobs="${SIM_JOBS:-2}"
scans="${SCANS:-range-images}"
budget_min="${BUDGET_MIN:-75}"
pos_radius="${POS_RADIUS:-10}"
neg_radius="${NEG_RADIUS:-20}"
vlad_init="${VLAD_INIT:-kmeans}"
lr="${LR:-1e-4}"
seed="${SEED:-1}"
choose="${WEIGHTS:-last}"
lr_decay="${LR_DECAY:-linear}"
if [ "$lr_decay" = none ]; then
  lr_decay_from="${LR_DECAY_FROM:-0}"
else
  lr_decay_from="${LR_DECAY_FROM:-0.8}"
fi
keep_columns="${KEEP_COLUMNS:-0.5}"
keep_columns_until="${KEEP_COLUMNS_UNTIL:-0.8}"
batch_places="${BATCH_PLACES:-16}"
place_views="${PLACE_VIEWS:-2}"
loss="${LOSS:-batch-hard}"
# batch-hard's margin on euclidean distances unless DISTANCE says otherwise; multi-similarity has
# none (DISTANCE=euclidean with it is refused below)
distance="${DISTANCE:-}"
positive_min_distance="${POSITIVE_MIN_DISTANCE:-0}"
lateral_shift="${LATERAL_SHIFT:-0}"
lateral_shift_probability="${LATERAL_SHIFT_PROBABILITY:-0.5}"
lane_offset="${LANE_OFFSET:-0}"
memory="${MEMORY:-0}"
memory_from="${MEMORY_FROM:-200}"
memory_mining="${MEMORY_MINING:-semi-hard}"
precision="${PRECISION:-auto}"
case "$loss" in
  batch-hard | multi-similarity) ;;
  *)
    echo "LOSS: $loss is not batch-hard or multi-similarity" >&2
    exit 2
    ;;
esac
case "$precision" in
  # auto: the trainer picks bf16 where the CPU has AVX512-BF16 and says so; train.json records it
  auto | f32 | bf16) ;;
  *)
    echo "PRECISION: $precision is not auto, f32 or bf16" >&2
    exit 2
    ;;
esac
case "$lr_decay" in
  none | linear | cosine) ;;
  *)
    echo "LR_DECAY: $lr_decay is not none, linear or cosine" >&2
    exit 2
    ;;
esac
if ! awk -v f="$lr_decay_from" 'BEGIN { exit !(f ~ /^[0-9]*\.?[0-9]+$/ && f < 1) }'; then
  echo "LR_DECAY_FROM: $lr_decay_from is not a fraction of the training time in [0, 1)" >&2
  exit 2
fi
if [ "$lr_decay" = none ] && awk -v f="$lr_decay_from" 'BEGIN { exit !(f > 0) }'; then
  echo "LR_DECAY_FROM: $lr_decay_from is where LR_DECAY starts, and LR_DECAY is none: set LR_DECAY=linear or cosine" >&2
  exit 2
fi
case "$vlad_init" in
  kmeans | none) ;;
  *)
    echo "VLAD_INIT: $vlad_init is not kmeans or none" >&2
    exit 2
    ;;
esac
case "$distance" in
  "")
    if [ "$loss" = batch-hard ]; then distance=euclidean; fi
    ;;
  squared) ;;
  euclidean)
    if [ "$loss" != batch-hard ]; then
      echo "DISTANCE: $distance is batch-hard's margin; LOSS=$loss has none" >&2
      exit 2
    fi
    ;;
  *)
    echo "DISTANCE: $distance is not squared or euclidean" >&2
    exit 2
    ;;
esac
for s in $seeds; do
  if [ "$s" -ge 1000 ]; then
    echo "TRAIN_SEEDS: $s is not below 1000 (the seeds from 1000 on are for held-out checks)" >&2
    exit 2
  fi
done
case "$choose" in
  last | best | average) ;;
  *)
    echo "WEIGHTS: $choose is not last, best or average" >&2
    exit 2
    ;;
esac
tag="$(sensor_tag "$sensor")" || exit 2
val_is_training=0
for s in $seeds; do
  [ "$s" = "$val_seed" ] && val_is_training=1
done
if [ "$val_is_training" = 1 ]; then
  val_step="${VAL_STEP:-$step}"
else
  val_step="${VAL_STEP:-2}"
fi
for setting in "FRAMES=$frames" "VAL_FRAMES=$val_frames"; do
  if ! [[ "${setting#*=}" =~ ^[0-9]+$ ]] || [ "${setting#*=}" -eq 0 ]; then
    echo "${setting%%=*}: ${setting#*=} is not a positive whole number of frames" >&2
    exit 2
  fi
done
for setting in "STEP=$step" "VAL_STEP=$val_step"; do
  if ! awk -v m="${setting#*=}" 'BEGIN { exit !(m ~ /^[0-9]*\.?[0-9]+$/ && m > 0) }'; then
    echo "${setting%%=*}: ${setting#*=} is not a positive number of metres" >&2
    exit 2
  fi
done
# the in-session revisit gap: 80 m of frames unless given
positive_gap="${POSITIVE_GAP:-$(awk -v s="$step" 'BEGIN { g = 80 / s; print (g == int(g)) ? g : int(g) + 1 }')}"
if ! [[ "$positive_gap" =~ ^[0-9]+$ ]]; then
  echo "POSITIVE_GAP: $positive_gap is not a whole number of frames" >&2
  exit 2
fi
# whether two settings are the same number (VAL_STEP=4.0 is STEP=4)
same_number() { awk -v a="$1" -v b="$2" 'BEGIN { exit !(a + 0 == b + 0) }'; }
if [ "$val_is_training" = 1 ] && ! { same_number "$val_frames" "$frames" && same_number "$val_step" "$step"; }; then
  echo "VAL_SEED: $val_seed is a training city simulated with FRAMES=$frames STEP=$step; VAL_FRAMES=$val_frames VAL_STEP=$val_step would simulate its sessions again over the training scans" >&2
  exit 2
fi
if ! [ "$sim_jobs" -ge 1 ] 2>/dev/null; then
  echo "SIM_JOBS: $sim_jobs is not a positive whole number" >&2
  exit 2
fi
if ! [ "$val_every" -ge 1 ] 2>/dev/null; then
  echo "VAL_EVERY: $val_every is not a positive whole number of steps" >&2
  exit 2
fi
case "$scans" in
  points) ;;
  range-images) tag="$tag-range" ;;
  *)
    echo "SCANS: $scans is not range-images or points" >&2
    exit 2
    ;;
esac
if [ "$lateral_shift" != 0 ] && [ "$scans" != points ]; then
  echo "LATERAL_SHIFT: $lateral_shift makes its views from point clouds: set SCANS=points" >&2
  exit 2
fi
mkdir -p "$out/data"
# the folders, named once: a session's own drive, and session 1's route in the next lane
sim_dir() { # seed session
  echo "$out/data/city$1-s$2$tag"
}
next_lane_dir() { # seed
  echo "$out/data/city$1-s3-route1-left$lane_offset$tag"
}
sim() { # seed session frames [step]
  simulate_cached "$bin" "$1" "$2" "$3" "${4:-$step}" "$(sim_dir "$1" "$2")" --sensor "$sensor" --scans "$scans"
}
next_lane() { # seed: session 1's route, LANE_OFFSET m to its left, in session 3's world
  simulate_cached "$bin" "$1" 3 "$frames" "$step" "$(next_lane_dir "$1")" \
    --route-session 1 --lane-offset "$lane_offset" --sensor "$sensor" --scans "$scans"
}
if [ "$lane_offset" = 0 ]; then
  what="sessions 1 and 2"
else
  what="sessions 1 and 2, and session 1's route $lane_offset m to its left in session 3's world"
fi
echo "== simulating: training cities $seeds ($what, $frames frames), validation city $val_seed" >&2
# SIM_JOBS simulations at a time (one keeps about 1.3 of two cores busy); a failed one stops the
# recipe (`wait -n` returns its status to `set -e`), and the others with it
trap 'rc=$?; jobs -p | xargs -r kill 2>/dev/null; exit $rc' EXIT
running=0
start_sim() { # COMMAND...: in the background, waiting for one to end when SIM_JOBS run
  "$@" >/dev/null &
  running=$((running + 1))
  if [ "$running" -ge "$sim_jobs" ]; then
    wait -n
    running=$((running - 1))
  fi
}
groups=()
for s in $seeds; do
  start_sim sim "$s" 1 "$frames"
  start_sim sim "$s" 2 "$frames"
  group="$(sim_dir "$s" 1),$(sim_dir "$s" 2)"
  if [ "$lane_offset" != 0 ]; then
    start_sim next_lane "$s"
    group="$group,$(next_lane_dir "$s")"
  fi
  groups+=("$group")
done
if [ "$val_is_training" = 0 ]; then
  start_sim sim "$val_seed" 1 "$val_frames" "$val_step"
  start_sim sim "$val_seed" 2 "$val_frames" "$val_step"
fi
while [ "$running" -gt 0 ]; do
  wait -n
  running=$((running - 1))
done
val_db="$(sim_dir "$val_seed" 1)"
val_q="$(sim_dir "$val_seed" 2)"
elapsed=$(( $(date +%s) - start ))
# the training gets what is left of the budget (whole minutes), less 5 for loading the images,
# the first and last validations and saving (about 3 for 24 000 images; 4 left a run 4 s over)
minutes=$(( budget_min - (elapsed + 59) / 60 - 5 ))
echo "== training for at most $minutes minutes, --precision $precision (simulation took ${elapsed} s)" >&2
# the budget ends the run: 40 epochs of 375 steps is more than any run here reaches (the 4
# epochs of earlier versions stopped a run on half of each image's columns after 60 minutes)
memory_args=(--memory "$memory" --memory-from "$memory_from")
if [ "$memory" != 0 ] && [ "$loss" = batch-hard ]; then
  memory_args+=(--memory-mining "$memory_mining")
fi
loss_args=(--loss "$loss")
if [ "$loss" = batch-hard ]; then
  loss_args+=(--distance "$distance")
fi
# glibc: the blocks above its largest heap threshold (32 MiB; `overlapd train` sets that and keeps
# freed heap) as transparent huge pages, so that a step does not fault them in by 4 kB pages
# again (2.9 -> 2.4 s a step, measured 2026-12-20 beside the binary without either)
GLIBC_TUNABLES="${GLIBC_TUNABLES:+$GLIBC_TUNABLES:}glibc.malloc.hugetlb=1" \
"$bin" train "${loss_args[@]}" --sensor "$sensor" --train "${groups[@]}" \
  --val "$val_db" --val-query "$val_q" --val-every "$val_every" \
  --init random:7 --lr "$lr" --warmup 100 --lr-decay "$lr_decay" --lr-decay-from "$lr_decay_from" --clip-grad 10 --batch-places "$batch_places" --place-views "$place_views" \
  --pos-radius "$pos_radius" --positive-gap "$positive_gap" --positive-min-distance "$positive_min_distance" --vlad-init "$vlad_init" --keep-columns "$keep_columns" --keep-columns-until "$keep_columns_until" \
  --lateral-shift "$lateral_shift" --lateral-shift-probability "$lateral_shift_probability" --neg-radius "$neg_radius" "${memory_args[@]}" --margin 0.5 --lr-gamma 1 \
  --epochs "$epochs" --max-tuples "$epoch_steps" --max-minutes "$minutes" --seed "$seed" --precision "$precision" \
  --out "$out/run"
# the weights: the last, the best-validated checkpoint (the latest of equals), or the mean of the
# second half's checkpoints; printed as one line: the trainer's validation Recall@1 of the file
# when it has one ("-" when not), then the file names
picked="$(python3 - "$out/run" "$choose" <<'PY'
import json, sys, os
run, choose = sys.argv[1], sys.argv[2]
log = json.load(open(os.path.join(run, "train.json")))
name = lambda step: "step-%06d.safetensors" % step
vals = [v for v in log.get("val", []) if os.path.exists(os.path.join(run, name(v["step"])))]
if not vals and choose != "last":
    sys.exit("WEIGHTS=%s: no validated checkpoint in %s (the run ended before its first validation)" % (choose, run))
recall = {name(v["step"]): "%r" % v["recall_at_1"] for v in vals}
steps = len(log["steps"])
if choose == "last":
    # a run stopped by its time budget validated and saved its last step; one that finished its
    # epochs ends with its last epoch's weights
    last = [name(steps), "epoch-%03d.safetensors" % len(log.get("epochs", []))]
    found = [f for f in last if os.path.exists(os.path.join(run, f))]
    if not found:
        sys.exit("no weights of the last step (%d) in %s" % (steps, run))
    print("the last weights, step %d" % steps, file=sys.stderr)
    print(recall.get(found[0], "-"), found[0])
elif choose == "best":
    b = max(vals, key=lambda v: (v["recall_at_1"], v["step"]))
    print("best validation Recall@1 %.4f at step %d" % (b["recall_at_1"], b["step"]), file=sys.stderr)
    print(recall[name(b["step"])], name(b["step"]))
else:
    last = max(v["step"] for v in vals)
    tail = [v["step"] for v in vals if 2 * v["step"] >= last]
    print("averaging the checkpoints of steps %s" % ", ".join(map(str, tail)), file=sys.stderr)
    print("-", " ".join(name(s) for s in tail))
PY
)"
read -r val_r1 files <<<"$picked"
read -r -a files <<<"$files"
if [ "${#files[@]}" -eq 1 ]; then
  cp "$out/run/${files[0]}" "$out/weights.safetensors"
else
  (cd "$out/run" && "$bin" average --out ../weights.safetensors "${files[@]}") >&2
fi
# weights the trainer did not validate (a mean, or a finished run's last epoch) are validated
# here, with the trainer's protocol (eval's place recognition on the same city and queries)
if [ "$val_r1" = "-" ]; then
  "$bin" eval --weights "$out/weights.safetensors" --sensor "$sensor" "$val_db" --query-seq "$val_q" --distance-threshold 10 \
    --out "$out/val-eval" >&2
  val_r1="$(python3 -c 'import json, sys; print(repr(json.load(open(sys.argv[1]))["recall_at_1"]))' "$out/val-eval/report.json")"
fi
python3 - "$out/run/train.json" "$out/train.json" "$choose" "$start" "$val_r1" "${files[@]}" <<'PY'
import json, sys, time
log = json.load(open(sys.argv[1]))
log["recipe"] = {
    "script": "scripts/train-sim.sh",
    "choice": sys.argv[3],
    "weights": sys.argv[6:],
    "val_recall_at_1": float(sys.argv[5]),
    "wall_s": round(time.time() - int(sys.argv[4]), 1),
}
json.dump(log, open(sys.argv[2], "w"), indent=1)
PY
echo "weights: $out/weights.safetensors ($choose: ${files[*]}), log: $out/train.json, wall $(( $(date +%s) - start )) s" >&2
