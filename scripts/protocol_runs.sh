#!/usr/bin/env bash
# The runs behind docs/results.md, "The robocluster protocol (issue 15)": trainings under the
# `robocluster` protocol and the recipe without its demonstrations, each followed by a
# 1000-mission evaluation of the model `train` selected on held-out missions (`--seed 99`) and,
# for the protocol's runs, on the evaluation missions (`evaluate`'s default seed 0), with the
# last model beside it (`--pick last`); and the best fixed rule of each set (`tune-static`,
# then the same 1000 missions). Finished runs are reused, so the script can be stopped and started again.
#
# Usage: scripts/protocol_runs.sh OUT_DIR JOB...
#   JOB = KIND:SET:SEED, KIND one of
#     R   BDQ, `train --protocol robocluster` as it was measured in docs/results.md: a
#         learning step at every auction (`train_every = 1`, pinned by a learner file; the
#         protocol learns every 4th auction since kinds X11 and X12 measured that)
#     M   MA-T, the same
#     A   MA-S, the same
#     B   BDQ, the robocluster recipe without demonstrations (learner file below)
#     T   BDQ, issue 22's combined recipe with Table VII's memory and target period, 400
#         missions (learner file below; trained, not evaluated: an ablation row)
#     N G L J P   BDQ, the B recipe with one of issue 15's levers (ablation rows, like B):
#         N 3-step returns, G 2 gradient steps per auction, L the learning rate decayed
#         linearly to a tenth over the 200 missions, J joint exploration (all branches or
#         none), P prioritized replay (alpha 0.6, beta 0.4 to 1)
#     F   BDQ, the B recipe with three times the failure penalty (`[reward] failure = -30`,
#         the default is -10)
#     K   BDQ, the B recipe with Boltzmann exploration (per branch, a softmax of the online
#         Q-values at a temperature falling geometrically from 1 to 0.01 over the epsilon
#         schedule's decay)
#     Q W BDQ, the B recipe with another reward (issue 15's reward lever): Q without the
#         weakest battery's term (min_battery = 0), W with four times it (min_battery = 20)
#     E H I O  BDQ, the B recipe with another reward's weights (the defaults are progress 20,
#         time 0.05, min_battery 5, success 10, failure -10): E three times the success
#         reward (success = 30), H twice the progress weight (progress = 40), I four times the
#         time cost (time = 0.2), O every weight divided by ten (the TD errors then mostly stay
#         inside the Huber loss's quadratic zone)
#     X1 X2  BDQ, the B recipe with per-branch epsilon schedules (`branch_epsilon`; the B
#         recipe's shared one is 1 to 0.05 over 160 of the 200 missions): X1 the two battery
#         thresholds decay over all 200 missions and the five task counts over 80, X2 the
#         reverse (counts over 200, thresholds over 80)
#     X3  BDQ, the B recipe with NoisyNet exploration (factorised noise on the head layers,
#         sigma_0 = 0.5; epsilon unused)
#     D   BDQ, the B recipe for 400 missions (issue 15's whole budget)
#     C   BDQ, the B recipe for 400 missions with joint exploration and the learning rate
#         decayed linearly to a tenth over them (the two levers whose seeds spread least)
#     U   MA-T, the B recipe (every sub-agent), 200 missions
#     V   MA-T, the B recipe for 400 missions with the learning rate decayed linearly to a
#         tenth over them (joint exploration is per-branch exploration for its one-branch
#         sub-agents)
#     Y Z MA-T, the U recipe with one lever, 200 missions: Y Boltzmann exploration (as K),
#         Z the learning rate decayed linearly to a tenth over the 200 missions (as L)
#     X4  MA-T, the U recipe with NoisyNet exploration (as X3, every sub-agent), 200 missions
#     X5  BDQ, the X3 recipe (NoisyNet) for 400 missions
#     X8  MA-T, the X4 recipe (NoisyNet) for 400 missions
#     X6  BDQ, `train --protocol robocluster` with NoisyNet exploration (as X3; an ablation
#         row of the protocol: held-out missions only). X6, X7, X9 and X10 learn at every
#         auction, as R does
#     X7  MA-T, the same (`--protocol robocluster`, NoisyNet on every sub-agent)
#     X9 X10  BDQ, X6 with NoisyNet's noise at the demonstrations' scale: sigma_0 = 2 (on the
#         pre-trained networks the noise then moves relative Q-values by about half the
#         margin, 0.8) and sigma_0 = 4 (by about the margin; examples/noisy_actions --sigma-0)
#     X11 X12  BDQ and MA-T (every sub-agent), `train --protocol robocluster` with one
#         learning step every 4th auction (`train_every = 4`, Mnih et al.'s update frequency;
#         R's is 1): the protocol's cost against its learning (ablation rows). This is
#         now the protocol's own setting: X11 and X12 are what `--protocol robocluster`
#         trains today
#     S   the best fixed rule of SET (SEED ignored)
#   ROBOCLUSTER=path/to/binary to reuse a build. Run several in parallel on different jobs;
#   then RAYON_NUM_THREADS=1 keeps each on one core (`train` otherwise takes a second thread
#   for its learner when it can: docs/PERFORMANCE.md).
# Then: python3 scripts/protocol_summary.py OUT_DIR
set -euo pipefail
OUT=${1:?usage: protocol_runs.sh OUT_DIR JOB...}
shift
RC=${ROBOCLUSTER:-cargo run -q --release -p robocluster-trainer --}
mkdir -p "$OUT"
# The robocluster protocol's learner settings without its demonstrations, on the `paper`
# protocol's plan with the robocluster protocol's missions and curve: what RL alone reaches
# with the same stability changes.
# Issue 22's combined recipe (the T row, with Table VII's memory and target period) and the
# same with the robocluster protocol's memory and target period (the B row).
# Each learner file is written to a temporary name and renamed, so that a run started in
# parallel never reads one half written.
put() { local tmp; tmp=$(mktemp "$1.XXXXXX"); cat >"$tmp"; mv -f "$tmp" "$1"; }
put "$OUT/table-vii-target.toml" <<'TOML'
[bdq]
learning_rate = 1e-4
loss = { Huber = 1.0 }
init = "xavier-zero-bias"
learning_starts = 1000
TOML
{ cat "$OUT/table-vii-target.toml"; printf 'memory_capacity = 10000\ntarget_update_every = 2000\n'; } |
  put "$OUT/no-demos.toml"
# lever ID LINES [BASE]: BASE's learner file (default no-demos) plus LINES, as lever-ID.toml.
lever() { { cat "$OUT/${3:-no-demos}.toml"; printf '%s\n' "$2"; } | put "$OUT/lever-$1.toml"; }
lever N 'n_step = 3'
lever G 'gradient_steps = 2'
lever L 'lr_decay = { final_fraction = 0.1, episodes_to_final = 200 }'
lever J 'exploration = "joint"'
lever P 'priority = { alpha = 0.6, beta_start = 0.4, beta_episodes = 200, epsilon = 1e-6 }'
lever K 'exploration = { boltzmann = { start = 1.0, end = 0.01 } }'
lever F '[reward]
failure = -30.0'
lever Q '[reward]
min_battery = 0.0'
lever W '[reward]
min_battery = 20.0'
lever E '[reward]
success = 30.0'
lever H '[reward]
progress = 40.0'
lever I '[reward]
time = 0.2'
lever O '[reward]
progress = 2.0
time = 0.005
min_battery = 0.5
success = 1.0
failure = -1.0'
# branch_schedules T C: seven per-branch schedules from 1 to 0.05, the two thresholds' over
# T missions and the five counts' over C.
branch_schedules() {
  local t="{ start = 1.0, end = 0.05, decay_episodes = $1 }" c="{ start = 1.0, end = 0.05, decay_episodes = $2 }"
  printf 'branch_epsilon = [%s, %s, %s, %s, %s, %s, %s]' "$t" "$t" "$c" "$c" "$c" "$c" "$c"
}
lever X1 "$(branch_schedules 200 80)"
lever X2 "$(branch_schedules 80 200)"
lever X3 'exploration = { noisy = { sigma_0 = 0.5 } }'
lever X5 'exploration = { noisy = { sigma_0 = 0.5 } }'
lever D ''
# R, M, A and the protocol's NoisyNet rows: the protocol learning at every auction, as their
# rows in docs/results.md were measured.
printf 'protocol = "robocluster"\n[bdq]\ntrain_every = 1\n' | put "$OUT/every-auction-bdq.toml"
printf 'protocol = "robocluster"\n[multi.agent]\ntrain_every = 1\n' | put "$OUT/every-auction-multi.toml"
for k in X6:0.5 X9:2.0 X10:4.0; do
  printf 'protocol = "robocluster"\n[bdq]\ntrain_every = 1\nexploration = { noisy = { sigma_0 = %s } }\n' "${k#*:}" |
    put "$OUT/lever-${k%%:*}.toml"
done
printf 'protocol = "robocluster"\n[multi.agent]\ntrain_every = 1\nexploration = { noisy = { sigma_0 = 0.5 } }\n' |
  put "$OUT/lever-X7.toml"
printf 'protocol = "robocluster"\n[bdq]\ntrain_every = 4\n' | put "$OUT/lever-X11.toml"
printf 'protocol = "robocluster"\n[multi.agent]\ntrain_every = 4\n' | put "$OUT/lever-X12.toml"
sed 's/^\[bdq\]$/[multi.agent]/' "$OUT/no-demos.toml" | put "$OUT/lever-U.toml"
lever V 'lr_decay = { final_fraction = 0.1, episodes_to_final = 400 }' lever-U
lever Y 'exploration = { boltzmann = { start = 1.0, end = 0.01 } }' lever-U
lever Z 'lr_decay = { final_fraction = 0.1, episodes_to_final = 200 }' lever-U
lever X4 'exploration = { noisy = { sigma_0 = 0.5 } }' lever-U
lever X8 'exploration = { noisy = { sigma_0 = 0.5 } }' lever-U
lever C 'exploration = "joint"
lr_decay = { final_fraction = 0.1, episodes_to_final = 400 }'
run() { echo "+ robocluster $*" >>"$OUT/commands.log"; $RC "$@"; }
failed=0
for job in "$@"; do
  IFS=: read -r kind set seed <<<"$job"
  dir="$OUT/$kind-set$set-s$seed"
  [ -f "$dir/eval.json" ] && { [ -f "$dir/last-eval.json" ] || { [ "$kind" = S ] && [ -f "$dir/heldout.json" ]; }; } && continue
  ablation=false
  case $kind in T|B|N|G|L|J|K|F|E|H|I|O|X1|X2|X3|X4|X5|X6|X7|X8|X9|X10|X11|X12|P|Q|W|C|D|U|V|Y|Z) ablation=true ;; esac
  # The protocol's ablation rows also evaluate their last model (below).
  protocol_ablation=false
  case $kind in X6|X7|X9|X10|X11|X12) protocol_ablation=true ;; esac
  [ -f "$dir/heldout.json" ] && $ablation &&
    { ! $protocol_ablation || [ -f "$dir/last-heldout.json" ]; } && continue
  case $kind in
    S)
      mkdir -p "$dir"
      [ -f "$dir/tune.json" ] || run tune-static --set "$set" --out "$dir/tune.json" >"$dir.log" 2>&1
      action=$(python3 -c 'import json,sys; print(",".join(map(str, json.load(open(sys.argv[1]))["best"]["levels"])))' "$dir/tune.json")
      [ -f "$dir/eval.json" ] ||
        run evaluate --method static --action "$action" --set "$set" --missions 1000 --threads 1 \
          --out "$dir/eval.json" >>"$dir.log" 2>&1
      # The same rule on the ablation rows' held-out missions (seed 99): their yardstick.
      run evaluate --method static --action "$action" --set "$set" --missions 1000 --seed 99 \
        --threads 1 --out "$dir/heldout.json" >>"$dir.log" 2>&1
      continue ;;
    R) method=bdq; args=(--protocol robocluster --learner "$OUT/every-auction-bdq.toml") ;;
    X6|X9|X10|X11) method=bdq; args=(--protocol robocluster --learner "$OUT/lever-$kind.toml") ;;
    X7|X12) method=ma-t; args=(--protocol robocluster --learner "$OUT/lever-$kind.toml") ;;
    M) method=ma-t; args=(--protocol robocluster --learner "$OUT/every-auction-multi.toml") ;;
    A) method=ma-s; args=(--protocol robocluster --learner "$OUT/every-auction-multi.toml") ;;
    B) method=bdq
       args=(--learner "$OUT/no-demos.toml" --missions 200 --select-every 20 --select-missions 100) ;;
    N|G|L|J|K|F|E|H|I|O|X1|X2|X3|P|Q|W) method=bdq
       args=(--learner "$OUT/lever-$kind.toml" --missions 200 --select-every 20 --select-missions 100) ;;
    C|D|X5) method=bdq
       args=(--learner "$OUT/lever-$kind.toml" --missions 400 --select-every 20 --select-missions 100) ;;
    U|Y|Z|X4) method=ma-t
       args=(--learner "$OUT/lever-$kind.toml" --missions 200 --select-every 20 --select-missions 100) ;;
    V|X8) method=ma-t
       args=(--learner "$OUT/lever-$kind.toml" --missions 400 --select-every 20 --select-missions 100) ;;
    T) method=bdq
       args=(--learner "$OUT/table-vii-target.toml" --missions 400 --select-every 20 --select-missions 100) ;;
    *) echo "unknown job $job" >&2; exit 2 ;;
  esac
  if [ ! -f "$dir/model.bpk" ] && [ ! -d "$dir/model" ]; then
    # A training that fails (e.g. MA-T refusing a demonstrator its mask disqualifies) is
    # reported with its log and the other jobs go on; the script then exits 1.
    if ! run train --method "$method" --set "$set" --seed "$seed" --out "$dir" --force \
      "${args[@]}" >"$dir.log" 2>&1; then
      echo "$job failed: $(tail -1 "$dir.log")" >&2
      failed=1
      continue
    fi
  fi
  # Every trained run: its selected model on 1000 held-out missions (seed 99: neither its
  # selection missions nor the evaluation missions), the ablation's unbiased column.
  [ -f "$dir/heldout.json" ] ||
    run evaluate --method "$method" --model "$dir" --set "$set" --missions 1000 --seed 99 \
      --threads 1 --out "$dir/heldout.json" >>"$dir.log" 2>&1
  # The protocol's ablation rows: their last model on the same held-out missions, what the
  # learning after the pre-trained model gave.
  if $protocol_ablation && [ ! -f "$dir/last-heldout.json" ]; then
    run evaluate --method "$method" --model "$dir" --pick last --set "$set" --missions 1000 \
      --seed 99 --threads 1 --out "$dir/last-heldout.json" >>"$dir.log" 2>&1
  fi
  $ablation && continue   # ablation rows: no evaluation missions
  [ -f "$dir/eval.json" ] ||
    run evaluate --method "$method" --model "$dir" --set "$set" --missions 1000 --threads 1 \
      --out "$dir/eval.json" >>"$dir.log" 2>&1
  # The model after the last training mission on the same missions: what the learning after
  # the pre-trained model gave, beside the model selection kept.
  run evaluate --method "$method" --model "$dir" --pick last --set "$set" --missions 1000 \
    --threads 1 --out "$dir/last-eval.json" >>"$dir.log" 2>&1
done
exit $failed
