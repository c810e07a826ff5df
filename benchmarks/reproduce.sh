#!/usr/bin/env bash
# Reproduce the paper's runs on one GPU, one step per figure (RESULTS.md), and the benchmark
# (BENCHMARKS.md). Run from anywhere; it works in the repository root.
#
#   bash benchmarks/reproduce.sh fig3|fig4|fig5|bench|all ...
#
#   fig3   OP3 SelMo, 1e5 episodes; then the emergence timeline (every snapshot x 20 rollouts) and
#          videos of the snapshots nearest 0, 5e4 and 1e5 episodes and of the best on each walking
#          reward (the run's videos/); $FIG_DIR/op3_timeline.{png,csv}, $FIG_DIR/op3_training.png
#   fig4   JACO SelMo, 1e5 episodes; the timeline and a video of the best lift_red snapshot;
#          $FIG_DIR/jaco_timeline.{png,csv}, $FIG_DIR/jaco_training.png
#   fig5   on lift_red: RHPO with 5 skills from the early, mid and late phase of fig4's bank and
#          without skills, and SAC-X with the reach_red and move_red auxiliaries, $SEEDS seeds each
#          (one process per configuration, seeds batched); their curves in $FIG_DIR/fig5.png
#   bench  python benchmarks/benchmark.py: env steps/s, learner updates/s, one SelMo iteration;
#          writes its table into BENCHMARKS.md
#   all    fig3 fig4 fig5 bench
#
# Durations on one H200 (RESULTS.md): fig3 7.6 min (67 s compile, 5 min 42 s of training, 45 s of
# evaluation; measured, videos not timed); fig4 19.3 min of training after a ~1 min compile
# (projected from 47.6K episodes); fig5 2.2-2.8 h at 5 seeds (predicted; 4.7 h as 25 one-seed runs
# at the measured rates).
#
# Environment:
#   RUN_ROOT   where the run directories go, relative to the repository root (default runs/reproduce:
#              fig3/, fig4/, fig5/ under it; each step writes STEP.provenance.txt there)
#   FIG_DIR    where the figures go (default docs, over the committed ones)
#   SEEDS      seeds per Fig 5 configuration (default 5, the paper's)
#   BANK       Fig 5's skills: a selmo_mjx.py JACO run directory or bank (default: fig4's newest run)
#   PYTHON     the interpreter (default python)
#   SELMO_ARGS, RHPO_ARGS, SACX_ARGS, BENCH_ARGS   extra flags for selmo_mjx.py, rhpo_mjx.py,
#              sacx_mjx.py, benchmarks/benchmark.py; a flag given here wins over the step's own
# e.g. a few-minute check on a CPU:
#   SELMO_ARGS="--total-episodes 20 --num-envs 4 --model-replay-size 64 --policy-replay-size 64
#   --batch-size 8 --eval-rollouts 2 --no-capture-video" RUN_ROOT=/tmp/r FIG_DIR=/tmp/r bash benchmarks/reproduce.sh fig3
set -euo pipefail
cd "$(dirname "$0")/.."

RUN_ROOT=${RUN_ROOT:-runs/reproduce}
FIG_DIR=${FIG_DIR:-docs}
SEEDS=${SEEDS:-5}
BANK=${BANK:-}
PYTHON=${PYTHON:-python}
SELMO_ARGS=${SELMO_ARGS:-}
RHPO_ARGS=${RHPO_ARGS:-}
SACX_ARGS=${SACX_ARGS:-}
BENCH_ARGS=${BENCH_ARGS:-}
# shellcheck source=benchmarks/side_by_side.sh
source benchmarks/side_by_side.sh  # provenance
# Headless rendering for the videos: EGL on a machine with an NVIDIA driver (set osmesa on a CPU).
if [ -z "${MUJOCO_GL:-}" ] && command -v nvidia-smi > /dev/null; then export MUJOCO_GL=egl; fi

usage() {
  echo "usage: bash benchmarks/reproduce.sh fig3|fig4|fig5|bench|all ...  (see the head of $0)" >&2
  exit 2
}

log() { echo "[$(date +%T)] $*"; }

# The newest run directory NAME__* under DIR, or nothing.
newest() { { ls -td "$1/$2"__* 2>/dev/null || true; } | head -1; }

# Date, commit, card and jax of the runs, beside them: what RESULTS.md states for each figure.
provenance_of() {
  mkdir -p "$RUN_ROOT"
  { echo "step: $1"; provenance; } > "$RUN_ROOT/$1.provenance.txt"
  cat "$RUN_ROOT/$1.provenance.txt"
}

# selmo ENV NAME TAGS VIDEO_FLAGS...: a 1e5-episode SelMo run with its timeline and videos, then its
# figures as $FIG_DIR/NAME_timeline.{png,csv} and $FIG_DIR/NAME_training.png (training rollouts, TAGS).
selmo() {
  local env=$1 name=$2 tags=$3; shift 3
  local root=$RUN_ROOT/$name run
  log "$name: python selmo_mjx.py --env $env --run-root $root $* $SELMO_ARGS"
  # shellcheck disable=SC2086  # SELMO_ARGS is a list of flags
  $PYTHON selmo_mjx.py --env "$env" --run-root "$root" "$@" $SELMO_ARGS
  run=$(newest "$root" "${env}__selmo")
  mkdir -p "$FIG_DIR"
  cp "$run/timeline.png" "$FIG_DIR/${env}_timeline.png"
  cp "$run/timeline.csv" "$FIG_DIR/${env}_timeline.csv"
  # shellcheck disable=SC2086  # tags: one word each
  $PYTHON benchmarks/plot_training.py "$run" "$FIG_DIR/${env}_training.png" --tags $tags
  log "$name: run $run; figures in $FIG_DIR/${env}_*"
}

fig3() {
  provenance_of fig3
  selmo op3 fig3 "charts/episode_length task/walk_forward_return task/walk_backward_return curiosity/reward_mean" \
    --capture-video --video-at-episodes 0 50000 100000 --video-best-on walk_forward walk_backward
}

fig4() {
  provenance_of fig4
  selmo jaco fig4 "task/reach_red_return task/move_red_return task/lift_red_return curiosity/reward_mean losses/model_loss" \
    --capture-video --video-best-on lift_red
}

fig5() {
  provenance_of fig5
  local bank=${BANK:-$(newest "$RUN_ROOT/fig4" jaco__selmo)}
  [ -n "$bank" ] || { echo "fig5: no JACO bank: run fig4 first or set BANK" >&2; exit 1; }
  local root=$RUN_ROOT/fig5 stamp phase skills
  mkdir -p "$root"
  stamp=$(mktemp "$root/.started.XXXXXX")  # this step's runs are the ones newer than this file
  for phase in early mid late none; do
    skills=(--bank "$bank"); [ "$phase" = none ] && skills=()
    log "fig5: python rhpo_mjx.py --phase $phase ${skills[*]} --seed 1 --num-seeds $SEEDS --run-root $root $RHPO_ARGS"
    # shellcheck disable=SC2086
    $PYTHON rhpo_mjx.py --phase "$phase" "${skills[@]}" --seed 1 --num-seeds "$SEEDS" --run-root "$root" $RHPO_ARGS
  done
  log "fig5: python sacx_mjx.py --task lift_red --aux reach_red move_red --seed 1 --num-seeds $SEEDS --run-root $root $SACX_ARGS"
  # shellcheck disable=SC2086
  $PYTHON sacx_mjx.py --task lift_red --aux reach_red move_red --seed 1 --num-seeds "$SEEDS" --run-root "$root" $SACX_ARGS
  local groups=() label pattern runs
  for label in early mid late none sacx; do
    pattern=jaco__rhpo_${label}__*; [ "$label" = sacx ] && pattern=jaco__sacx__*
    runs=$(find "$root" -mindepth 1 -maxdepth 1 -type d -name "$pattern" -newer "$stamp" | sort | paste -sd,)
    [ -n "$runs" ] || { echo "fig5: no $label runs under $root" >&2; exit 1; }
    groups+=("$label=$runs")
  done
  rm -f "$stamp"
  mkdir -p "$FIG_DIR"
  $PYTHON -m common plot-curves --out "$FIG_DIR/fig5.png" "${groups[@]}"
}

bench() {
  provenance_of bench
  # shellcheck disable=SC2086
  $PYTHON benchmarks/benchmark.py $BENCH_ARGS
}

[ $# -gt 0 ] || usage
steps=()
for step in "$@"; do
  case $step in
    fig3 | fig4 | fig5 | bench) steps+=("$step") ;;
    all) steps+=(fig3 fig4 fig5 bench) ;;
    *) echo "unknown step '$step'" >&2; usage ;;
  esac
done
for step in "${steps[@]}"; do
  log "start $step"
  "$step"
  log "end $step"
done
