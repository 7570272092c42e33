#!/usr/bin/env bash
# The runs behind docs/results.md, "Learner stability (issue 22)": BDQ on set 1, 40 training
# missions (the paper's protocol), 5 training seeds per row, one change to Table VII's settings
# at a time and then all together. Each training selects models on training-side seeds
# (`train`'s default: every 5 missions, 20 greedy missions); its last and its best model are
# then evaluated on the same 1000 evaluation missions (`evaluate`'s default seed 0). The best
# fixed rule (`tune-static --set 1`) is evaluated on the same missions. Finished runs are
# reused, so the script can be stopped and started again.
#
# Usage: scripts/learner_ablation.sh OUT_DIR [ROWS...]
#   ROWS: any of table-vii lr-1e-4 huber xavier start-1000 combined (default: all, in order)
#   ROBOCLUSTER=path/to/binary to reuse a build; SEEDS="1 2 3 4 5" to change the seeds.
# Writes OUT_DIR/ablation.csv (one line per row, model and seed) and prints the summary table
# (scripts/learner_ablation.py).
set -euo pipefail
OUT=${1:?usage: learner_ablation.sh OUT_DIR [ROWS...]}
shift
ROWS=${*:-table-vii lr-1e-4 huber xavier start-1000 combined}
SEEDS=${SEEDS:-1 2 3 4 5}
RC=${ROBOCLUSTER:-cargo run -q --release -p robocluster-trainer --}
mkdir -p "$OUT"
run() { echo "+ robocluster $*" >>"$OUT/commands.log"; $RC "$@" >>"$OUT/stdout.log"; }

learner_toml() {
  case "$1" in
    table-vii) printf '' ;;
    lr-1e-4) printf '[bdq]\nlearning_rate = 1e-4\n' ;;
    huber) printf '[bdq]\nloss = { Huber = 1.0 }\n' ;;
    xavier) printf '[bdq]\ninit = "xavier-zero-bias"\n' ;;
    start-1000) printf '[bdq]\nlearning_starts = 1000\n' ;;
    combined)
      printf '[bdq]\nlearning_rate = 1e-4\nloss = { Huber = 1.0 }\ninit = "xavier-zero-bias"\nlearning_starts = 1000\n' ;;
    *) echo "unknown row $1" >&2; exit 2 ;;
  esac
}

# The best fixed rule on the same evaluation missions.
if [ ! -f "$OUT/static/eval.json" ]; then
  mkdir -p "$OUT/static"
  run tune-static --set 1 --out "$OUT/static/tune.json"
  action=$(python3 -c 'import json,sys; print(",".join(map(str, json.load(open(sys.argv[1]))["best"]["levels"])))' "$OUT/static/tune.json")
  run evaluate --method static --action "$action" --set 1 --missions 1000 --threads 1 \
    --out "$OUT/static/eval.json"
fi

for row in $ROWS; do
  learner_toml "$row" >"$OUT/$row.toml"
  for seed in $SEEDS; do
    dir="$OUT/$row/seed$seed"
    if [ ! -f "$dir/last/model.bpk" ]; then
      args=()
      [ -s "$OUT/$row.toml" ] && args=(--learner "$OUT/$row.toml")
      run train --method bdq --set 1 --missions 40 --seed "$seed" --out "$dir" "${args[@]}"
    fi
    for pick in last best; do
      [ -f "$dir/eval-$pick.json" ] ||
        run evaluate --method bdq --model "$dir" --pick "$pick" --set 1 --missions 1000 \
          --threads 1 --out "$dir/eval-$pick.json"
    done
  done
done
python3 "$(dirname "$0")/learner_ablation.py" "$OUT"
