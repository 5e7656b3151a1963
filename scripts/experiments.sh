#!/usr/bin/env bash
# Reproduce the paper's Table I/II comparisons: train every listed setting
# for 1M steps (8 vehicles), evaluate on the 50 reference seeds, and print
# one table row per run. Two runs at a time, one thread each.
#
#   scripts/experiments.sh [OUT_DIR]        (default: runs/experiments)
#
# Edit SETTINGS to choose algorithms, scenarios and seeds.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/experiments}
mkdir -p "$out"
cargo build --release --quiet
bin=target/release/macacc

SETTINGS=(
  "macacc catchup" "macacc slowdown" "macacc catchup --quantize 1"
  "ia2c catchup" "ia2c slowdown" "fprint catchup" "fprint slowdown"
  "consensus catchup" "consensus slowdown"
  "neurcomm catchup" "neurcomm slowdown" "commnet catchup" "commnet slowdown"
  "dial catchup" "dial slowdown"
)
SEEDS=(1 2 3)

jobs=()
for s in "${SETTINGS[@]}"; do
  read -r alg scen extra <<<"$s"
  for seed in "${SEEDS[@]}"; do
    name="${alg}${extra:+_q${extra##* }}_${scen}_s${seed}"
    jobs+=("$name --algorithm $alg --scenario $scen --seed $seed $extra")
  done
done

run_one() {
  local name=$1; shift
  [ -f "$out/$name/model.safetensors" ] && return 0
  RAYON_NUM_THREADS=1 "$bin" train --output "$out/$name" "$@" 2>"$out/$name.log" \
    && "$bin" evaluate --run "$out/$name" --output "$out/$name/eval.json" >/dev/null
}
export -f run_one; export out bin
printf '%s\n' "${jobs[@]}" | xargs -P 2 -I{} bash -c 'run_one {}'

printf '%-34s %10s %12s %13s %10s\n' run reward avg_headway avg_velocity collisions
for d in "$out"/*/; do
  [ -f "$d/eval.json" ] || continue
  python3 - "$d" <<'PY'
import json, sys, os
d = sys.argv[1]
s = json.load(open(os.path.join(d, "eval.json")))["summary"]
f = lambda x: "-" if x is None else f"{x:.2f}"
print(f"{os.path.basename(d.rstrip('/')):<34} {s['reward']:>10.2f} {f(s['avg_headway']):>12} {f(s['avg_velocity']):>13} {s['collisions']:>7}/{s['episodes']}")
PY
done
