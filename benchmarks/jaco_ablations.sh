#!/usr/bin/env bash
# JACO ablations of the lifting that curiosity should find (RESULTS.md, section 2): several
# selmo_mjx.py runs side by side on one GPU, one process each, every one to EPISODES episodes.
#
#   bash benchmarks/jaco_ablations.sh start CONFIG...   launch the runs in the background
#   bash benchmarks/jaco_ablations.sh wait SECONDS      print their status every minute until all end
#   bash benchmarks/jaco_ablations.sh status            one line per run (benchmarks/ablation_summary.py)
#   bash benchmarks/jaco_ablations.sh pack DIR          scalars, timelines, configs and logs into DIR/ablations.tgz
#   bash benchmarks/jaco_ablations.sh export CONFIG STRIDE DIR  every STRIDE-th snapshot of CONFIG's bank
#                                                      (common.export_bank) as DIR/CONFIG_bank.tgz
#   bash benchmarks/jaco_ablations.sh gpu SECONDS CONFIG...  one device call: install .whl if present,
#                                                      start CONFIGs unless running, wait, pack into $OUT
#
# A CONFIG may carry its own episode count, CONFIG:EPISODES (e.g. literal:12000), over EPISODES.
#
# CONFIGs, each one change against the current defaults or the earlier ones (episodes in brackets):
#   A         the literal world model (s' = f(s, a), the paper's Eq. 1), touch left out of the reward [35K]
#   B         A with 4 policy steps per model step [20K]
#   literal   the literal world model, touch kept [35K]
#   norm      literal with --normalize-reward-dims, touch kept: no dimension named [35K]
#   grip      A on the firm-grip hand (--env-config firm_grip=true) [35K]
#   bounds    only the reach bounds (acme's stddev dual)
#   stddev    only the stddev dual that can move (wide bounds)
#   all       the current defaults: reach bounds and the stddev dual
#   no_touch  all, with the fingertip touch readings left out of the curiosity reward
#   ratio2    all, with 2 policy steps per model step (each D_pi label drawn about twice as often)
#
# Environment: ROOT (run directories and logs, default runs/ablations), EPISODES (overrides each
# config's own count; 35K is past the paper's lifting window of 20K-35K), STOP_S (a guard: each run
# also stops after this many seconds, default 0 = no limit, and a stopped run skips its end-of-run
# evaluation), EVAL_EVERY (snapshots between in-training evaluations, default 10), EXTRA_ARGS (more selmo_mjx.py flags for every run), PYTHON (default python).
# Runs share the card: memory is allocated on demand, not preallocated per process.
set -euo pipefail
cd "$(dirname "$0")/.."

ROOT=${ROOT:-runs/ablations}
EPISODES=${EPISODES:-}
STOP_S=${STOP_S:-0}
EVAL_EVERY=${EVAL_EVERY:-10}
EXTRA_ARGS=${EXTRA_ARGS:-}
PYTHON=${PYTHON:-python}
# shellcheck source=benchmarks/side_by_side.sh
source benchmarks/side_by_side.sh

A_FLAGS="--no-predict-delta --reward-exclude fingertip_sensors"

flags_for() {
  case $1 in
    A) echo "$A_FLAGS" ;;
    B) echo "$A_FLAGS --policy-steps-ratio 4" ;;
    literal) echo "--no-predict-delta" ;;
    norm) echo "--no-predict-delta --normalize-reward-dims" ;;
    grip) echo "$A_FLAGS --env-config firm_grip=true" ;;
    bounds) echo "--epsilon-stddev 1e-6 --init-log-alpha-stddev 1000" ;;
    stddev) echo "--env-config wide_observation_bounds=true" ;;
    all) echo "" ;;
    no_touch) echo "--reward-exclude fingertip_sensors" ;;
    ratio2) echo "--policy-steps-ratio 2" ;;
    *) echo "jaco_ablations.sh: unknown config '$1' (A B literal norm grip bounds stddev all no_touch ratio2)" >&2; return 2 ;;
  esac
}

episodes_for() {
  if [ "$1" != "${1#*:}" ]; then echo "${1#*:}"; elif [ -n "$EPISODES" ]; then echo "$EPISODES";
  elif [ "$1" = B ]; then echo 20000; else echo 35000; fi
}

usage() {
  echo "usage: bash benchmarks/jaco_ablations.sh start CONFIG... | wait SECONDS | status | pack DIR | export CONFIG STRIDE DIR | gpu SECONDS CONFIG..." >&2
  exit 2
}

runs() { ls -d "$ROOT"/jaco__abl_*__* 2>/dev/null || true; }

status() {
  local r
  r=$(runs)
  [ -n "$r" ] || { echo "no runs under $ROOT"; return 0; }
  # shellcheck disable=SC2086
  $PYTHON benchmarks/ablation_summary.py $r --json "$ROOT/summary.json" || true
  log_lines
}

start() {
  local spec c
  for c in "$@"; do flags_for "${c%%:*}" > /dev/null || exit 2; done
  mkdir -p "$ROOT" && provenance > "$ROOT/provenance.txt"
  for spec in "$@"; do
    c=${spec%%:*}
    launch "$c" "$PYTHON selmo_mjx.py --env jaco --exp-name abl_$c --run-root $ROOT --total-episodes \
$(episodes_for "$spec") --stop-after-s $STOP_S --checkpoint-every 0 --checkpoint-every-s 0 \
--eval-every-snapshots $EVAL_EVERY $(flags_for "$c") $EXTRA_ARGS"
  done
}

pack() {
  status > /dev/null
  mkdir -p "$1"
    files=$(cd "$ROOT" && ls -d ./*.log ./*.cmd provenance.txt summary.json jaco__abl_*__*/events.* jaco__abl_*__*/config.json \
      jaco__abl_*__*/timeline.* jaco__abl_*__*/bank/manifest.json 2>/dev/null || true)
  # shellcheck disable=SC2086
  tar -czf "$1/ablations.tgz" -C "$ROOT" $files
  ls -la "$1/ablations.tgz"
}

export_bank() {
  local src
  src=$(ls -d "$ROOT"/jaco__abl_"$1"__*/bank 2>/dev/null | tail -1)
  [ -n "$src" ] || { echo "jaco_ablations.sh export: no bank of config '$1' under $ROOT" >&2; exit 2; }
  mkdir -p "$3"
  rm -rf "$ROOT/export_$1"
  [ ! -d /tmp/site ] || export PYTHONPATH=$PWD:/tmp/site
  $PYTHON -c "import sys, common; b = common.export_bank(sys.argv[1], sys.argv[2], stride=int(sys.argv[3])); \
print(len(b), 'snapshots, episodes', b.episodes.min(), '-', b.episodes.max())" "$src" "$ROOT/export_$1" "$2"
  tar -czf "$3/$1_bank.tgz" -C "$ROOT" "export_$1"
  ls -la "$3/$1_bank.tgz"
}

case ${1:-} in
  start) shift; [ $# -gt 0 ] || usage; start "$@" ;;
  wait) [ $# -eq 2 ] || usage; wait_runs "$2" ;;
  status) status ;;
  pack) [ $# -eq 2 ] || usage; pack "$2" ;;
  export) [ $# -eq 4 ] || usage; export_bank "$2" "$3" "$4" ;;
  gpu)
    [ $# -ge 3 ] || usage
    [ -n "${OUT:-}" ] || { echo "jaco_ablations.sh gpu: \$OUT is unset; run it through the device tool" >&2; exit 2; }
    seconds=$2; shift 2
    gpu_site
    [ -n "$(runs)" ] || start "$@"
    wait_runs "$seconds"
    pack "$OUT"
    ;;
  *) usage ;;
esac
