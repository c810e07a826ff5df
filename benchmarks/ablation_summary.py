"""One line per selmo_mjx.py run of what tells the JACO ablations apart, read from TensorBoard.

    python benchmarks/ablation_summary.py RUN_DIR [RUN_DIR ...] [--json OUT.json]

Per run: iterations, episodes, median seconds per iteration, learner updates; lift_red of the
snapshots evaluated during training (`timeline/`, policy mean, 20 rollouts; its maximum, raw and
smoothed over the evaluated points, and the episodes of the points at >= 5) and of the training
rollouts; the policy stddev; the curiosity reward; and the observation groups with the largest
share of the world model's squared error over all dimensions, those left out of the reward
included (mean over the last 20 iterations).
"""

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from common import exponential_smooth  # noqa: E402
from tb_scalars import read_scalars  # noqa: E402  (this folder is on sys.path when a script here runs)

LIFT = 5.0  # the bar: smoothed lift_red of the snapshots >= 5 (steps with the cube held up)


def summarise(run_dir: str) -> dict:
    s = read_scalars(run_dir)

    def last(tag, n=20):  # mean over the last n iterations that ran updates (the others log 0)
        if tag not in s:
            return float("nan")
        gate = s["perf/policy_updates" if tag.startswith("mpo/") else "perf/model_updates"]["values"]
        v = [x for x, g in zip(s[tag]["values"], gate) if g > 0][-n:]
        return float(np.mean(v)) if v else float("nan")

    out = {"run": os.path.basename(os.path.normpath(run_dir))}
    if "charts/episodes" not in s:
        return {**out, "iterations": 0}
    out.update(
        iterations=s["charts/episodes"]["steps"][-1],
        episodes=int(s["charts/episodes"]["values"][-1]),
        iteration_s=float(np.median(s["perf/iteration_s"]["values"])) if "perf/iteration_s" in s else None,
        model_updates=int(np.sum(s.get("perf/model_updates", {}).get("values", []))),
        policy_updates=int(np.sum(s.get("perf/policy_updates", {}).get("values", []))),
    )
    for task in ("lift_red", "lift_blue", "reach_red", "move_red"):
        tl = s.get(f"timeline/{task}_return")
        if tl:
            v = np.asarray(tl["values"])
            out[f"timeline_{task}_max"] = float(v.max())
            out[f"timeline_{task}_max_at"] = int(tl["steps"][int(v.argmax())])
            out[f"timeline_{task}_smoothed_max"] = float(exponential_smooth(v).max())  # over the evaluated points
            if task.startswith("lift"):
                out[f"timeline_{task}_ge{LIFT:g}_at"] = [int(e) for e, x in zip(tl["steps"], v) if x >= LIFT]
        tr = s.get(f"task/{task}_return")
        if tr:
            out[f"train_{task}_max"] = float(np.max(tr["values"]))
    out.update(
        pi_stddev=last("mpo/pi_stddev"), reward_mean=last("curiosity/reward_mean"), model_loss=last("losses/model_loss")
    )
    shares = {t.split("/", 1)[1]: last(t) for t in s if t.startswith("curiosity_share/")}
    out["top_shares"] = dict(sorted(shares.items(), key=lambda kv: -kv[1])[:5])
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--json", help="also write the summaries to this file")
    a = p.parse_args()
    rows = [summarise(r) for r in a.runs]
    for r in rows:
        shares = " ".join(f"{k}={v:.2f}" for k, v in r.get("top_shares", {}).items())
        print(
            f"{r['run']}: it={r.get('iterations')} ep={r.get('episodes')} s/it={r.get('iteration_s') or 0:.2f} "
            f"updates={r.get('model_updates')}+{r.get('policy_updates')} "
            f"lift_red(timeline max {r.get('timeline_lift_red_max', float('nan')):.1f} at {r.get('timeline_lift_red_max_at')}, "
            f"smoothed {r.get('timeline_lift_red_smoothed_max', float('nan')):.1f}, "
            f">={LIFT:g} at {r.get(f'timeline_lift_red_ge{LIFT:g}_at')}) train_lift_max={r.get('train_lift_red_max', float('nan')):.2f} "
            f"reach_red_max={r.get('timeline_reach_red_max', float('nan')):.1f} std={r.get('pi_stddev', float('nan')):.3f} "
            f"r={r.get('reward_mean', float('nan')):.3f} shares: {shares}"
        )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
