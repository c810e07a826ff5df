"""Plot training scalars of a selmo_mjx.py run against episodes and env steps (RESULTS.md figures).

    python benchmarks/plot_training.py RUN_DIR OUT.png --tags charts/episode_length

One row per tag; left column against completed training episodes, right column against env steps
(the two disagree a lot early on, when 1024 actors finish many short episodes per iteration).
"""

import dataclasses
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import tyro  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from tb_scalars import read_scalars  # noqa: E402  (this folder is on sys.path when a script here runs)


@dataclasses.dataclass
class Args:
    run_dir: tyro.conf.Positional[str]
    """A selmo_mjx.py run directory (its TensorBoard event file)."""
    out: tyro.conf.Positional[str]
    """The PNG to write."""
    tags: tuple[str, ...] = ("charts/episode_length",)
    """Per-iteration scalars to plot, one row each."""


def main(a: Args) -> None:
    s = read_scalars(a.run_dir)
    missing = [t for t in a.tags if t not in s]
    if missing:
        raise SystemExit(f"plot_training.py: error: {missing} not in {a.run_dir}; it has {sorted(s)}")
    # Every per-iteration scalar is logged at step = iteration, so the x series line up by index.
    xs = {"training episodes": s["charts/episodes"]["values"], "env steps": s["charts/env_steps"]["values"]}
    fig, axes = plt.subplots(len(a.tags), 2, figsize=(9, 2.8 * len(a.tags)), squeeze=False)
    for row, tag in zip(axes, a.tags):
        for ax, (xlabel, x) in zip(row, xs.items()):
            ax.plot(x, s[tag]["values"], lw=1.2)
            ax.set_xlabel(xlabel)
            ax.set_ylabel(tag.split("/", 1)[1])
            ax.grid(alpha=0.3)
    fig.suptitle(
        f"{os.path.basename(os.path.normpath(a.run_dir))}: per-iteration mean over the exploration rollouts", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(a.out, dpi=100)
    print(a.out)


if __name__ == "__main__":
    main(tyro.cli(Args))
