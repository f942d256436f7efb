#!/usr/bin/env bash
# The training recipe on simulated cities, models/city-kitti64.toml, run end to end into OUT_DIR
# (docs/training.md). Usage: scripts/train-sim.sh OUT_DIR [--set KEY=VALUE]... [--resume last]
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: $0 OUT_DIR [--set KEY=VALUE]... [--resume last]" >&2
  exit 2
fi
out="$1"
shift
. "$(dirname "$0")/lib.sh"
# glibc: the blocks above the trainer's heap threshold (32 MiB) as transparent huge pages, so that
# a step does not fault them in by 4 kB pages again (docs/experiments.md: 2.9 -> 2.4 s a step)
GLIBC_TUNABLES="${GLIBC_TUNABLES:+$GLIBC_TUNABLES:}glibc.malloc.hugetlb=1" \
  exec "$(overlapd_bin)" train --recipe "$(dirname "$0")/../models/city-kitti64.toml" --out "$out" "$@"
