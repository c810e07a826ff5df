"""The frozen skills of an RHPO run (rhpo_mjx.py): K snapshots of a SelMo bank, drawn from the
episode interval of --phase early, mid or late, or with --phase auto the K that cover the bank's
behaviour map; and which skill flags each --phase does not read. The `args` here are rhpo_mjx's.

    load_skills(args, obs_size, act_size, snapshot_apply) -> Skills
    stack_skills([skills of each seed]) -> params [S, K, ...] or None
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional, Sequence

import numpy as np

from common._lazy import jax, jnp
from common.bank import load_policy_bank
from common.behaviour import auto_skill_indices, interval_skill_indices
from common.cli import ignored_flags
from common.evaluate import bank_behaviour
from common.run import make_env

# The skill flags each --phase does not read.
PHASE_IGNORES = {
    "none": ("bank", "num_skills", "skill_seed", "allow_partial_interval", "early", "mid", "late"),
    "auto": ("skill_seed", "allow_partial_interval", "early", "mid", "late"),
    "early": ("mid", "late"),
    "mid": ("early", "late"),
    "late": ("early", "mid"),
}


class Skills(NamedTuple):
    """The frozen components: stacked snapshot params (leading axis K) and how to run them."""

    params: Any  # pytree, leading axis K; None when K = 0
    indices: tuple  # positions in the bank
    episodes: tuple  # training episodes of each chosen snapshot
    obs_low: np.ndarray  # the bank's observation normaliser
    obs_high: np.ndarray
    init_scale: float  # the snapshots' Gaussian-head constants (bank config)
    min_scale: float
    bank_path: Optional[str]

    @property
    def num(self) -> int:
        return len(self.indices)


def snapshot_scales(cfg: dict) -> tuple[float, float]:
    """The snapshots' Gaussian-head constants (init_scale, min_scale) from their bank's config."""
    return float(cfg.get("policy_init_scale", 0.7)), float(cfg.get("policy_min_scale", 1e-6))


def phase_interval(args: Any) -> Optional[tuple[int, int]]:
    """The episode interval of --phase early, mid or late; None for auto and none."""
    return tuple(getattr(args, args.phase)) if args.phase in ("early", "mid", "late") else None


def load_skills(args: Any, obs_size: int, act_size: int, snapshot_apply: Callable) -> Skills:
    """The K frozen snapshots of `args` (none for --phase none), run by `snapshot_apply(params, raw
    obs, obs_bounds, init_scale, min_scale) -> (mean, stddev)`; one-line errors for a missing,
    damaged, wrong-env or wrong-shape bank and a too-short interval."""
    if args.phase == "none":
        return Skills(None, (), (), np.zeros(0, np.float32), np.zeros(0, np.float32), 0.7, 1e-6, None)
    if not args.bank:
        raise ValueError(
            f"--phase {args.phase} needs --bank (a selmo_mjx.py run directory or bank); "
            "use --phase none for the no-skill baseline"
        )
    path, bank = load_policy_bank(args.bank, args.env, obs_size, act_size)  # BankError says why
    scales = snapshot_scales(bank.config or {})
    if args.phase == "auto":
        later = int(np.sum(bank.episodes != 0))  # checked before an evaluation of the bank
        if later < args.num_skills:
            raise ValueError(
                f"snapshot bank has {later} snapshots besides the initial policy, "
                f"--num-skills {args.num_skills} needs at least {args.num_skills}"
            )
        bounds = (jnp.asarray(bank.obs_low), jnp.asarray(bank.obs_high))

        def policy(params, obs):  # the snapshot's clipped mean, as selmo_mjx.py evaluates it
            return jnp.clip(snapshot_apply(params, obs, bounds, *scales)[0], -1.0, 1.0)

        behaviour = bank_behaviour(path, bank, make_env(args), policy)  # read, else evaluated
        idx = auto_skill_indices(bank.episodes, behaviour, args.num_skills)
    else:
        seed = args.seed if args.skill_seed is None else args.skill_seed
        idx = interval_skill_indices(
            bank.episodes, phase_interval(args), args.num_skills, seed, args.allow_partial_interval
        )
    params = jax.tree.map(lambda x: np.asarray(x)[idx], bank.params)
    return Skills(
        params,
        tuple(int(i) for i in idx),
        tuple(int(bank.episodes[i]) for i in idx),
        np.asarray(bank.obs_low, np.float32),
        np.asarray(bank.obs_high, np.float32),
        *scales,
        path,
    )


def stack_skills(skills: Sequence[Skills]):
    """The seeds' frozen snapshot params stacked [S, K, ...] (None without skills)."""
    if skills[0].params is None:
        return None
    return jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *[sk.params for sk in skills])


def phase_ignored(args: Any) -> list[str]:
    """One line for each skill flag given that this --phase does not read (PHASE_IGNORES)."""
    why = {
        "none": "--phase none uses no skills",
        "auto": "--phase auto picks the skills that cover the bank's behaviours",
    }
    return ignored_flags(
        args, PHASE_IGNORES[args.phase], why.get(args.phase, f"--phase {args.phase} draws from --{args.phase}")
    )
