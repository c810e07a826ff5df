"""The stop the signal tests of the three scripts share: a signal during iteration 3, and a copy of
the run directory taken right after the checkpoint of iteration 2 (what a kill -9 there leaves)."""

import os
import shutil
import time

import common


def signal_in_iteration_3(monkeypatch, signum: int, killed: str) -> None:
    """`signum` arrives in iteration 3 of the next run; `killed` gets the run directory as it was
    right after the checkpoint of iteration 2."""
    save, due = common.run.save_checkpoint, common.run.checkpoint_due

    def save_then_copy(run_dir, step, state, meta):
        save(run_dir, step, state, meta)
        if step == 2:
            shutil.copytree(run_dir, killed)

    def due_then_signal(iteration, *rest):
        if iteration == 3:
            os.kill(os.getpid(), signum)
            time.sleep(0.5)  # for the thread that watches for signals
        return due(iteration, *rest)

    monkeypatch.setattr(common.run, "save_checkpoint", save_then_copy)
    monkeypatch.setattr(common.run, "checkpoint_due", due_then_signal)
