#!/usr/bin/env bash
# The GPU measurements and runs that BENCHMARKS.md and RESULTS.md list as queued, as named steps,
# so that one GPU session can start them all with one command and poll. Not part of the tests.
#
#   bash benchmarks/gpu_queue.sh prepare                 # here: copies of the "before" revisions
#   bash benchmarks/gpu_queue.sh run STEP...             # on the GPU machine, in the foreground
#   setsid nohup bash benchmarks/gpu_queue.sh run all > /tmp/queue.out 2>&1 < /dev/null &
#   bash benchmarks/gpu_queue.sh pack 500 30             # wait <= 500 s for the queue, packing every 30 s
#
# Steps (in `all`'s order; each writes STEP.log, and STEP.json where it measures, under $RESULTS):
#   learner      SelMo learner alone, OP3 and JACO, with a profile: the parallel-scan Retrace (3d22db2)
#   learner_seq  the same on the sequential-scan revision (before_96993cf), for the before/after
#   learner_bf16 the learner at bfloat16 matmul precision
#   envs         env steps/s, OP3 and JACO at 1024 and 4096 envs (with the auto-reset skip)
#   envs_noskip  the same on the revision before the skip (before_f2c0856)
#   fixed_seed   16-iteration OP3 runs: seed 1, seed 2 (the noise), bf16 and --interleave-learner-steps
#                at seed 1; their loss curves as JSON lines (benchmarks/tb_scalars.py)
#   jaco_selmo   JACO SelMo for $JACO_EPISODES episodes (default 35K: past the paper's lifting
#                window and RHPO's late phase), evaluated, with its timeline
#   fig5         RHPO early/mid/late/none on lift_red with skills from jaco_selmo's bank (or
#                $FIG5_BANK), and SAC-X ($FIG5_JOBS picks among sacx none early mid late): one
#                process each, its $FIG5_NUM_SEEDS seeds batched (--num-seeds), $FIG5_ENV_STEPS env
#                steps per seed, $FIG5_CONCURRENT processes at once
#   jaco_fig5    jaco_selmo and fig5 at once (not in `all`): each Fig 5 job starts as soon as the
#                bank holds its skills, so the pair should take about the JACO run plus RHPO late,
#                not the sum of all (a prediction; not yet timed on a GPU)
#   pack         small outputs (logs, JSON, CSVs, PNGs, TensorBoard events; no checkpoints or bank
#                chunks) into results.tgz, a bank subset ($SUBSET_PER_PHASE snapshots spread over each
#                phase, and the last: enough for a later lease's fig5 with FIG5_BANK) into
#                bank_subset.tgz, profile traces apart (with trace_summary.py's text in results.tgz)
#                into profile.tgz, all in $PACK_DIR; each archive replaced atomically, so one packed
#                while the lease ends mid-call is whole
# `run all` is every step in this order: longer than one 30-minute session, so name the steps.
#
# Environment: RESULTS (default /tmp/gpu_queue), PACK_DIR (default $OUT, else $RESULTS/pack),
# FIG5_PHASE_ENDS (default "10000 20000 30000"; set it with RHPO_ARGS' --early/--mid/--late),
# FIG5_JOBS, FIG5_BANK (a bank folder, e.g. an earlier lease's bank_subset), SUBSET_PER_PHASE (8),
# LEARNER_ENVS (default "op3 jaco": the envs of the three learner steps),
# SELMO_ARGS / RHPO_ARGS / SACX_ARGS: extra flags for every selmo_mjx.py / rhpo_mjx.py / sacx_mjx.py
# run (e.g. tiny sizes for a dry run on a CPU).
set -uo pipefail
cd "$(dirname "$0")/.."

RESULTS=${RESULTS:-/tmp/gpu_queue}
JACO_EPISODES=${JACO_EPISODES:-35000}
FIG5_NUM_SEEDS=${FIG5_NUM_SEEDS:-5}
FIG5_ENV_STEPS=${FIG5_ENV_STEPS:-20000000}
FIG5_CONCURRENT=${FIG5_CONCURRENT:-1}
FIG5_PHASE_ENDS=${FIG5_PHASE_ENDS:-10000 20000 30000}  # episodes at which early, mid, late end (rhpo's defaults)
FIG5_JOBS=${FIG5_JOBS:-sacx none early mid late}
FIG5_BANK=${FIG5_BANK:-}
SUBSET_PER_PHASE=${SUBSET_PER_PHASE:-8}  # > rhpo's 5 skills, so a returned subset can serve a later fig5
LEARNER_ENVS=${LEARNER_ENVS:-op3 jaco}
SELMO_ARGS=${SELMO_ARGS:-}
RHPO_ARGS=${RHPO_ARGS:-}
SACX_ARGS=${SACX_ARGS:-}
BEFORE_SEQ=.gpu/before_96993cf   # Retrace as a 50-step lax.scan
BEFORE_NOSKIP=.gpu/before_f2c0856  # every step computes the batched reset

log() { echo "[$(date +%T)] $*" | tee -a "$RESULTS/queue.log"; }

# One step: its own log, its exit status in the queue log; a failed step does not stop the queue.
step() {
  local name=$1; shift
  log "start $name"
  local t0=$SECONDS
  ( "$@" ) > "$RESULTS/$name.log" 2>&1
  log "end $name rc=$? $((SECONDS - t0)) s"
}

bench() {  # bench DIR NAME ARGS...: benchmarks/benchmark.py of the code in DIR
  local dir=$1 name=$2; shift 2
  (cd "$dir" && python3 benchmarks/benchmark.py --out-json "$RESULTS/$name.json" --out-md "$RESULTS/$name.md" "$@")
}

envs_at() {  # envs_at DIR NAME: env steps/s of OP3 and JACO at 1024 and 4096 envs
  (cd "$1" && python3 benchmarks/bench_envs.py --envs op3 jaco --sizes 1024 4096 --out-json "$RESULTS/$2.json")
}

fixed_seed() {
  local runs=$RESULTS/fixed_seed
  # selmo_mjx.py has no precision flag: JAX reads its default matmul precision from the environment.
  for spec in "seed1|default|--seed 1" "seed2|default|--seed 2" "bf16|bfloat16|--seed 1" \
              "interleave|default|--seed 1 --interleave-learner-steps"; do
    local name=${spec%%|*} rest=${spec#*|}
    JAX_DEFAULT_MATMUL_PRECISION=${rest%%|*} python3 selmo_mjx.py --env op3 --max-iterations 16 --checkpoint-every 0 \
      --no-evaluate-at-end --run-root "$runs/$name" ${rest#*|} $SELMO_ARGS || return
    python3 benchmarks/tb_scalars.py "$runs/$name"/* losses/ perf/ > "$RESULTS/fixed_seed_$name.jsonl" || return
  done
}

jaco_run() { ls -d "$RESULTS"/runs/jaco__selmo__* 2>/dev/null | head -1; }

jaco_selmo() {
  python3 selmo_mjx.py --env jaco --total-episodes "$JACO_EPISODES" --checkpoint-every 0 \
    --run-root "$RESULTS/runs" $SELMO_ARGS || return
  python3 benchmarks/tb_scalars.py "$(jaco_run)" > "$RESULTS/jaco_selmo_scalars.jsonl"
}

jaco_bank() { local run; run=$(jaco_run); [ -n "$run" ] && echo "$run/bank"; }

fig5_bank() {  # the bank Fig 5's RHPO runs take their skills from: $FIG5_BANK, else the JACO run's
  if [ -n "$FIG5_BANK" ]; then echo "$FIG5_BANK"; else jaco_bank; fi
}

bank_episodes() {  # the episode count of Fig 5's bank's newest snapshot; 0 while there is none
  local bank; bank=$(fig5_bank)
  [ -n "$bank" ] && [ -f "$bank/manifest.json" ] || { echo 0; return; }
  # The manifest is replaced atomically after each snapshot's chunk is written, so it can be read
  # while selmo_mjx.py runs.
  python3 -c 'import json, sys; c = json.load(open(sys.argv[1]))["chunks"]; print(c[-1]["episodes"][-1] if c else 0)' \
    "$bank/manifest.json" 2>/dev/null || echo 0
}

wait_for_bank() {  # wait_for_bank EPISODES [PID]: until the bank reaches EPISODES; fail if PID (the run) ends short
  until [ "$(bank_episodes)" -ge "$1" ]; do
    if [ -z "${2:-}" ] || ! kill -0 "$2" 2>/dev/null; then
      [ "$(bank_episodes)" -ge "$1" ]; return
    fi
    sleep 10
  done
}

# fig5 [SELMO_PID]: each job starts once its skills exist, i.e. once the JACO bank holds a snapshot at
# its phase's last episode (RHPO refuses a shorter bank). With jaco_selmo running beside it
# (SELMO_PID, the jaco_fig5 step) SAC-X and RHPO none start at once and early, mid, late as the
# bank grows; after a finished jaco_selmo they all start at once.
fig5() {
  local selmo_pid=${1:-} known
  for known in $FIG5_JOBS; do
    case $known in sacx | none | early | mid | late) ;;
      *) echo "fig5: unknown job '$known' in FIG5_JOBS; pick among sacx none early mid late"; return 2 ;; esac
  done
  local jobs=()  # "log name|bank episodes needed|script and flags"
  jobs+=("sacx|0|sacx_mjx.py --seed 1 --num-seeds $FIG5_NUM_SEEDS $SACX_ARGS")
  local phase need ends=(0 $FIG5_PHASE_ENDS) i=0
  for phase in none early mid late; do
    need=$((ends[i] > 0 ? ends[i] - 1 : 0)); i=$((i + 1))  # RHPO wants the last snapshot at >= end - 1
    jobs+=("rhpo_$phase|$need|rhpo_mjx.py --phase $phase --seed 1 --num-seeds $FIG5_NUM_SEEDS $RHPO_ARGS")
  done
  local job name cmd slots=$FIG5_CONCURRENT
  [ -n "$selmo_pid" ] && slots=$((slots + 1))  # the SelMo run is one of the shell's jobs too
  for job in "${jobs[@]}"; do
    name=${job%%|*}; need=${job#*|}; need=${need%%|*}; cmd=${job##*|}
    [[ " $FIG5_JOBS " == *" ${name#rhpo_} "* ]] || continue
    if [ "$need" -gt 0 ]; then
      wait_for_bank "$need" "$selmo_pid" || { echo "fig5: the JACO bank ends before episode $need; $name not run"; continue; }
      cmd="$cmd --bank $(fig5_bank)"
    fi
    while [ "$(jobs -rp | wc -l)" -ge "$slots" ]; do wait -n; done
    echo "[$(date +%T)] $cmd"
    # Memory on demand: the processes sharing the card have different needs.
    XLA_PYTHON_CLIENT_PREALLOCATE=false python3 $cmd --total-env-steps "$FIG5_ENV_STEPS" --checkpoint-every 0 \
      --run-root "$RESULTS/runs/fig5" > "$RESULTS/fig5_$name.log" 2>&1 &
  done
  local rc=0
  # Its own wait first: a bare `wait` forgets the exit statuses of the jobs it reaps.
  if [ -n "$selmo_pid" ] && ! wait "$selmo_pid"; then
    echo "fig5: the JACO SelMo run failed (jaco_selmo.log)"; rc=1
  fi
  wait
  local groups=() runs
  for name in early mid late none; do
    runs=$(ls -d "$RESULTS"/runs/fig5/jaco__rhpo_"$name"__* 2>/dev/null | paste -sd,)
    [ -n "$runs" ] && groups+=("$name=$runs")
  done
  runs=$(ls -d "$RESULTS"/runs/fig5/jaco__sacx__* 2>/dev/null | paste -sd,)
  [ -n "$runs" ] && groups+=("sacx=$runs")
  [ ${#groups[@]} -gt 0 ] || { echo "fig5: no runs to plot"; return 1; }
  python3 common.py plot-curves --out "$RESULTS/fig5.png" "${groups[@]}" || rc=1
  return $rc
}

# jaco_selmo and fig5 side by side on one card: Fig 5's bank-free runs and each RHPO phase start
# while the SelMo run is still making the later skills.
jaco_fig5() {
  XLA_PYTHON_CLIENT_PREALLOCATE=false jaco_selmo > "$RESULTS/jaco_selmo.log" 2>&1 &
  local pid=$!
  fig5 "$pid"
}

tgz() {  # tgz DST ARGS...: tar -czf ARGS into DST, replacing DST only once the archive is whole
  # Exit status 1 is tar's "a file changed as we read it" (a running job's log): the archive is whole.
  tar --warning=no-file-changed -czf "$1.part" "${@:2}"
  [ $? -le 1 ] && mv "$1.part" "$1"
}

pack() {
  local dst=${PACK_DIR:-${OUT:-$RESULTS/pack}}
  mkdir -p "$dst"
  local trace summary
  for trace in "$RESULTS"/profile/*/; do  # a trace can be large: its summary travels in results.tgz
    [ -d "$trace" ] || continue
    summary=$RESULTS/trace_summary_$(basename "$trace").txt
    # Summarised again only when a file of the trace is newer (pack runs every EVERY_S seconds).
    if [ ! -f "$summary" ] || [ -n "$(find "$trace" -type f -newer "$summary" | head -1)" ]; then
      python3 benchmarks/trace_summary.py "$trace" 25 > "$summary" 2>&1
    fi
  done
  tgz "$dst/results.tgz" -C "$RESULTS" --exclude=checkpoints --exclude='*.msgpack' --exclude=bank_subset \
    --exclude=profile . || return 1
  if [ -d "$RESULTS/profile" ]; then tgz "$dst/profile.tgz" -C "$RESULTS" profile || return 1; fi
  local bank; bank=$(jaco_bank)
  if [ -n "$bank" ] && [ -f "$bank/manifest.json" ]; then
    rm -rf "$RESULTS/bank_subset"
    # On the CPU: a second process on the card could take memory from the running jobs.
    JAX_PLATFORMS=cpu python3 - "$bank" "$RESULTS/bank_subset" "$SUBSET_PER_PHASE" $FIG5_PHASE_ENDS <<'EOF'
import sys, numpy as np, selmo_mjx
bank = selmo_mjx.load_bank(sys.argv[1])
# SUBSET_PER_PHASE snapshots spread evenly over each of RHPO's phases (episodes [0, end1),
# [end1, end2), [end2, end3) of FIG5_PHASE_ENDS), first and last included, and the bank's last.
per_phase, ends = int(sys.argv[3]), [0, *map(int, sys.argv[4:])]
picks = {len(bank) - 1}
for lo, hi in zip(ends, ends[1:]):
    idx = np.flatnonzero((bank.episodes >= lo) & (bank.episodes < hi))
    if idx.size:
        picks.update(int(i) for i in idx[np.linspace(0, idx.size - 1, per_phase).round().astype(int)])
selmo_mjx.export_bank(sys.argv[1], sys.argv[2], indices=sorted(picks))
EOF
    [ $? -eq 0 ] || return 1
    tgz "$dst/bank_subset.tgz" -C "$RESULTS" bank_subset || return 1
  fi
  ls -la "$dst"
}

case "${1:-}" in
  prepare)
    mkdir -p .gpu
    grep -qx '/.gpu/' .git/info/exclude 2>/dev/null || echo '/.gpu/' >> .git/info/exclude
    for dir in "$BEFORE_SEQ" "$BEFORE_NOSKIP"; do
      rm -rf "$dir" && mkdir -p "$dir" && git archive "${dir##*_}" -- . ':(exclude)docs' | tar -x -C "$dir" || exit 1
    done
    du -sh .gpu
    ;;
  pack)  # pack [WAIT_S [EVERY_S]]: wait until the queue is DONE or WAIT_S seconds passed, then pack
    # what exists; with EVERY_S, also pack every EVERY_S seconds while waiting, so that a lease
    # ending mid-call still brings back the last archives.
    deadline=$((SECONDS + ${2:-0})) every=${3:-0}
    next=$((SECONDS + every))
    until grep -qs DONE "$RESULTS/queue.log" || [ $SECONDS -ge $deadline ]; do
      sleep 5
      if [ "$every" -gt 0 ] && [ $SECONDS -ge $next ]; then pack > /dev/null; next=$((SECONDS + every)); fi
    done
    tail -n 30 "$RESULTS/queue.log"
    pack
    ;;
  run)
    shift
    [ "${1:-}" = all ] && set -- learner learner_seq learner_bf16 envs envs_noskip fixed_seed jaco_selmo fig5 pack
    mkdir -p "$RESULTS"
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader > "$RESULTS/card.txt" 2>&1
    python3 -c "import jax; print(jax.__version__, jax.devices())" >> "$RESULTS/card.txt" 2>&1
    for name in "$@"; do
      case $name in
        learner) step learner bench . learner --parts learner --learner-envs $LEARNER_ENVS --profile-dir "$RESULTS/profile" ;;
        learner_seq) step learner_seq bench "$BEFORE_SEQ" learner_seq --parts learner --learner-envs $LEARNER_ENVS ;;
        learner_bf16) step learner_bf16 bench . learner_bf16 --parts learner --learner-envs $LEARNER_ENVS --matmul-precision bfloat16 ;;
        envs) step envs envs_at . envs ;;
        envs_noskip) step envs_noskip envs_at "$BEFORE_NOSKIP" envs_noskip ;;
        fixed_seed | jaco_selmo | fig5 | jaco_fig5 | pack) step "$name" "$name" ;;
        *) log "unknown step $name"; exit 2 ;;
      esac
    done
    log DONE
    ;;
  *)
    sed -n '2,25p' "$0"
    exit 2
    ;;
esac
