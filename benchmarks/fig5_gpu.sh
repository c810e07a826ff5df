#!/usr/bin/env bash
# Fig 5 side by side on one GPU (RESULTS.md, section 3): RHPO on lift_red with 5 skills from the
# early, mid and late phase of $BANK and without skills, and SAC-X with the reach_red and move_red
# auxiliaries, one process per configuration, all to $STEPS env steps. reproduce.sh fig5 runs the
# same commands one after another at the full length.
#
#   bash benchmarks/fig5_gpu.sh start CONFIG...   launch the runs in the background (early mid late none sacx)
#   bash benchmarks/fig5_gpu.sh wait SECONDS      print the last log line of each every minute until all end
#   bash benchmarks/fig5_gpu.sh pack DIR          curves (fig5.png, fig5.csv), learning curves, event files,
#                                                 configs and logs into DIR
#   bash benchmarks/fig5_gpu.sh gpu SECONDS CONFIG...  one device call: install .whl if present, start
#                                                 CONFIGs unless running, wait, pack into $OUT
#
# Environment: ROOT (run directories and logs, default runs/fig5), BANK (default docs/jaco_bank),
# STEPS (env steps per run, default 6000000), SEEDS (seeds per process, default 1), EXTRA_ARGS (more
# flags for every run), PYTHON (default python).
set -euo pipefail
cd "$(dirname "$0")/.."

ROOT=${ROOT:-runs/fig5}
BANK=${BANK:-docs/jaco_bank}
STEPS=${STEPS:-6000000}
SEEDS=${SEEDS:-1}
EXTRA_ARGS=${EXTRA_ARGS:-}
PYTHON=${PYTHON:-python}
# shellcheck source=benchmarks/side_by_side.sh
source benchmarks/side_by_side.sh

usage() {
  echo "usage: bash benchmarks/fig5_gpu.sh start CONFIG... | wait SECONDS | pack DIR | gpu SECONDS CONFIG..." >&2
  exit 2
}

command_for() {
  local common="--seed 1 --num-seeds $SEEDS --total-env-steps $STEPS --run-root $ROOT --checkpoint-every 0 --checkpoint-every-s 0"
  case $1 in
    early | mid | late) echo "$PYTHON rhpo_mjx.py --phase $1 --bank $BANK $common $EXTRA_ARGS" ;;
    none) echo "$PYTHON rhpo_mjx.py --phase none $common $EXTRA_ARGS" ;;
    sacx) echo "$PYTHON sacx_mjx.py --task lift_red --aux reach_red move_red $common $EXTRA_ARGS" ;;
    *) echo "fig5_gpu.sh: unknown config '$1' (early mid late none sacx)" >&2; return 2 ;;
  esac
}

status() { log_lines; }

start() {
  local c
  for c in "$@"; do command_for "$c" > /dev/null || exit 2; done
  mkdir -p "$ROOT" && provenance > "$ROOT/provenance.txt"
  for c in "$@"; do launch "$c" "$(command_for "$c")"; done
}

# The run directories of each configuration, as plot-curves' LABEL=RUN,RUN groups (those with a curve).
groups() {
  local label pattern runs
  for label in early mid late none sacx; do
    pattern=jaco__rhpo_${label}__*; [ "$label" = sacx ] && pattern=jaco__sacx__*
    runs=$(find "$ROOT" -mindepth 2 -maxdepth 2 -name learning_curve.csv -path "$ROOT/$pattern/*" -printf '%h\n' | sort | paste -sd,)
    [ -z "$runs" ] || echo "$label=$runs"
  done
}

pack() {
  local files g
  mkdir -p "$1"
  status
  g=$(groups)
  # shellcheck disable=SC2086  # one group per word
  [ -z "$g" ] || $PYTHON -m common plot-curves --out "$1/fig5.png" $g || true
  files=$(cd "$ROOT" && ls -d ./*.log ./*.cmd provenance.txt jaco__*/events.* jaco__*/config.json jaco__*/learning_curve.csv 2>/dev/null || true)
  # shellcheck disable=SC2086
  tar -czf "$1/fig5_runs.tgz" -C "$ROOT" $files
  ls -la "$1"
}

case ${1:-} in
  start) shift; [ $# -gt 0 ] || usage; start "$@" ;;
  wait) [ $# -eq 2 ] || usage; wait_runs "$2" ;;
  pack) [ $# -eq 2 ] || usage; pack "$2" ;;
  gpu)
    [ $# -ge 3 ] || usage
    [ -n "${OUT:-}" ] || { echo "fig5_gpu.sh gpu: \$OUT is unset; run it through the device tool" >&2; exit 2; }
    seconds=$2; shift 2
    gpu_site
    [ -n "$(ls "$ROOT"/*.pid 2>/dev/null)" ] || start "$@"
    wait_runs "$seconds"
    pack "$OUT"
    ;;
  *) usage ;;
esac
