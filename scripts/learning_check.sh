#!/usr/bin/env bash
# The learning-quality check of issue 2: FRL with 3 UAVs on the paper mission, both states,
# with and without the safety rules, each evaluated on 100 unseen maps next to the
# gradient-following and random baselines. Two runs at a time (one per core).
# Usage: scripts/learning_check.sh [OUT] [SEEDS...]   (default: runs/learning_check 0)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/learning_check}
shift || true
SEEDS=${*:-0}
C=.venv/bin/companion
NO_RULES="--no-safety"
mkdir -p "$OUT"
jobs_run() {  # name, seed, state, rules...
    local name=$1 seed=$2 state=$3; shift 3
    local dir="$OUT/$name-s$seed"
    $C train --episodes 800 --state "$state" --seed "$seed" \
        "$@" --out "$dir" --no-progress > "$dir.log" 2>&1 || { echo "train $dir failed"; return 1; }
    $C evaluate --model "$dir/model.safetensors" "$@" --episodes 100 --json > "$dir.json"
}
for seed in $SEEDS; do
    jobs_run paper-rules "$seed" paper &
    jobs_run extended-rules "$seed" extended &
    wait
    jobs_run paper "$seed" paper $NO_RULES &
    jobs_run extended "$seed" extended $NO_RULES &
    wait
done
for p in gradient random; do
    $C evaluate --policy "$p" $NO_RULES --episodes 100 --json > "$OUT/$p.json"
    $C evaluate --policy "$p" --episodes 100 --json > "$OUT/$p-rules.json"
done
.venv/bin/python - "$OUT" <<'PY'
import json, re, sys
from pathlib import Path
out = Path(sys.argv[1])
print("| run | success | collided UAVs | collision episodes | arrival test | median steps | train s |")
print("|---|---|---|---|---|---|---|")
for js in sorted(out.glob("*.json")):
    s = json.loads(js.read_text())
    log = js.with_suffix(".log")
    m = re.search(r"in ([0-9.]+) s", log.read_text()) if log.exists() else None
    print(f"| {js.stem} | {s['success_rate']:.3f} | {s['collision_rate']:.3f} | "
          f"{s['collision_episode_rate']:.2f} | {s['arrival_test_rate']:.3f} | "
          f"{s['median_steps_to_source']} | {m.group(1) if m else '-'} |")
PY
echo "results in $OUT"
