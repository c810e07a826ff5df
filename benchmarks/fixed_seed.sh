#!/usr/bin/env bash
# Fixed-seed check of a refactor: tiny CPU runs of the three scripts, all their TensorBoard scalars
# (losses, duals, returns) written to one JSON, and two such JSONs compared value by value.
#
#   bash benchmarks/fixed_seed.sh run OUT.json        SelMo on OP3 and JACO, RHPO on the JACO bank, SAC-X
#   bash benchmarks/fixed_seed.sh compare A.json B.json   exits 1 and names the tags that differ
#
# Run it on the commit before a change and on the change (a clone each); ~15 min on 2 cores.
# perf/ and timing tags are left out: they measure the machine, not the computation.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}

case ${1:-} in
  run)
    [ $# -eq 2 ] || { echo "usage: bash benchmarks/fixed_seed.sh run OUT.json" >&2; exit 2; }
    out=$2; root=$(mktemp -d)
    common="--num-envs 4 --traj-len 10 --model-replay-size 64 --policy-replay-size 64 --batch-size 8 \
--samples-per-insert 4 --snapshot-every-episodes 5 --no-evaluate-at-end --eval-every-snapshots 0 --max-iterations 3"
    # shellcheck disable=SC2086
    $PYTHON selmo_mjx.py --env op3 --episode-length 20 --run-root "$root/selmo" $common > "$root/op3.log" 2>&1
    # shellcheck disable=SC2086
    $PYTHON selmo_mjx.py --env jaco --episode-length 20 --run-root "$root/selmo" $common --max-iterations 6 \
      > "$root/jaco.log" 2>&1
    bank=$(ls -d "$root"/selmo/jaco__*/bank)
    $PYTHON rhpo_mjx.py --env jaco --task lift_red --bank "$bank" --phase early --early 0 1000 --num-skills 2 \
      --allow-partial-interval \
      --run-root "$root/rhpo" --episode-length 8 --num-envs 2 --traj-len 4 --replay-size 16 --batch-size 2 \
      --samples-per-insert 2 --learning-starts 2 --total-env-steps 32 --eval-every 16 --eval-rollouts 2 \
      --policy-hidden 16 --high-level-hidden 16 --critic-hidden 16 16 --num-action-samples 3 \
      --target-update-period 3 > "$root/rhpo.log" 2>&1
    $PYTHON sacx_mjx.py --env jaco --task lift_red --run-root "$root/sacx" --num-envs 2 --traj-len 5 \
      --episode-length 10 --replay-size 16 --batch-size 2 --learner-steps 2 --learning-starts 4 \
      --total-env-steps 40 --schedule-period 5 --eval-rollouts 2 --eval-every 20 --policy-torso 16 \
      --policy-head 8 --critic-torso 16 --critic-head 8 --num-action-samples 3 --target-update-period 3 \
      > "$root/sacx.log" 2>&1
    $PYTHON - "$root" "$out" <<'EOF'
import glob, json, os, sys
sys.path.insert(0, "benchmarks")
from tb_scalars import read_scalars
root, out = sys.argv[1:]
scalars = {}
for run in sorted(glob.glob(os.path.join(root, "*", "*__*"))):
    name = os.path.basename(run).split("__")[0] + "/" + os.path.basename(os.path.dirname(run))
    for tag, s in read_scalars(run).items():
        if not tag.startswith(("perf/", "charts/sps", "charts/wall")):
            scalars[f"{name}:{tag}"] = s["values"]
json.dump(scalars, open(out, "w"), indent=0, sort_keys=True)
print(f"{len(scalars)} tags, {sum(map(len, scalars.values()))} values -> {out}")
EOF
    ;;
  compare)
    [ $# -eq 3 ] || { echo "usage: bash benchmarks/fixed_seed.sh compare A.json B.json" >&2; exit 2; }
    $PYTHON - "$2" "$3" <<'EOF'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:])
only = sorted(set(a) ^ set(b))
diff = sorted(t for t in set(a) & set(b) if a[t] != b[t])
for t in only:
    print(f"only in {'A' if t in a else 'B'}: {t}")
for t in diff:
    print(f"differs: {t}")
n = sum(len(a[t]) for t in set(a) & set(b))
print(f"{len(set(a) & set(b)) - len(diff)} of {len(set(a) | set(b))} tags identical ({n} values compared)")
sys.exit(1 if only or diff else 0)
EOF
    ;;
  *) echo "usage: bash benchmarks/fixed_seed.sh run OUT.json | compare A.json B.json" >&2; exit 2 ;;
esac
