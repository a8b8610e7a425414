#!/usr/bin/env bash
# The three studies' --smoke runs into OUT (about 2 min on 2 cores): run once before a restructure and
# once after, then `python benchmarks/guard/compare.py BEFORE/s/results AFTER/s/results BEFORE AFTER`
# (likewise b/ and p/); every result file must be equal but for timings and the folders' own paths.
set -euo pipefail
OUT=${1:?usage: smoke.sh OUT}
cd "$(dirname "$0")/../.."
rm -rf "$OUT" && mkdir -p "$OUT"
export MUJOCO_GL=egl
python benchmarks/study_rewards.py --smoke --out "$OUT/s" --results "$OUT/s/results" > "$OUT/rewards.log" 2>&1
python benchmarks/study_bc.py --smoke --out "$OUT/b" --reward-out "$OUT/b/reward" --results "$OUT/b/results" \
    > "$OUT/bc.log" 2>&1
python benchmarks/study_planning.py --smoke --out "$OUT/p" --reward-out "$OUT/p/reward" --results "$OUT/p/results" \
    > "$OUT/plan.log" 2>&1
