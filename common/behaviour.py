"""The behaviour analysis, the project's own method for reading a bank: what each snapshot did.

A snapshot's behaviour descriptor (`evaluate_policies`' "behaviour", from the states of its
rollouts, never a task reward) is the mean and std of each of the env's behaviour features.
Descriptors are standardised over the bank (z-scores per column), and

    behaviour_distances(descriptors) -> (S, S)   RMS distance in bank-wide stds per dimension
    novelty(descriptors) -> (S,)                 distance to the nearest EARLIER snapshot
    segment_phases(descriptors, threshold) -> (S,)   behaviour phases along training
    farthest_point_sampling(descriptors, k)      k snapshots that cover the behaviour space
                                                 (rhpo_mjx.py's --phase auto)
    pca_2d(descriptors)                          the behaviour map's coordinates (`common.plots`)

and the skill choice of rhpo_mjx.py: `interval_skill_indices` (a phase's snapshots, drawn) and
`auto_skill_indices` (those that cover the bank's behaviours).

Pure numpy functions of the descriptors; `evaluate_bank` writes them to BEHAVIOUR_CSV.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


NOVELTY_THRESHOLD = 0.5
"""Default novelty (`behaviour_distances` units) above which a snapshot starts a behaviour phase."""
MIN_PHASE_SNAPSHOTS = 3
"""Default shortest behaviour phase, in snapshots (`segment_phases`)."""


def behaviour_descriptor_names(feature_names: Sequence[str]) -> list[str]:
    """The columns of `evaluate_policies`' "behaviour": every feature's mean, then every one's std."""
    return [f"{n}_mean" for n in feature_names] + [f"{n}_std" for n in feature_names]


def standardise(x: np.ndarray) -> np.ndarray:
    """(S, D) z-scores of each column over the S rows (ddof 0). A column that does not vary (std at
    most 1e-6 of its largest magnitude: float32 noise of a constant) becomes 0 instead of noise."""
    x = np.asarray(x, np.float64)
    mean, std = x.mean(axis=0), x.std(axis=0)
    varies = std > 1e-6 * np.abs(x).max(axis=0)
    return np.where(varies, (x - mean) / np.where(varies, std, 1.0), 0.0)


def _standardised(descriptors) -> tuple[np.ndarray, int]:
    """`standardise`d descriptors and the number of columns that vary (at least 1)."""
    z = standardise(descriptors)
    return z, max(1, int(np.any(z != 0, axis=0).sum()))


def behaviour_distances(descriptors: np.ndarray) -> np.ndarray:
    """(S, S) distances between the snapshots' behaviours: Euclidean between `standardise`d
    descriptors, divided by sqrt(D'), D' the number of columns that vary. So 1 is a difference of
    one bank-wide std on every dimension (RMS), whatever the number of features (OP3's 60 and
    JACO's 30 alike), and two snapshots drawn at random from a bank lie about sqrt(2) apart."""
    z, dims = _standardised(descriptors)
    sq = np.sum(z * z, axis=1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * z @ z.T, 0.0)
    np.fill_diagonal(d2, 0.0)
    return np.sqrt(d2 / dims)


def novelty(descriptors: np.ndarray) -> np.ndarray:
    """(S,) each snapshot's `behaviour_distances` to the nearest EARLIER one (bank order: training
    episodes); inf for the first, which has none. The standardisation is over the whole bank."""
    d = behaviour_distances(descriptors)
    earlier = np.tril(np.ones(d.shape, bool), k=-1)
    return np.where(earlier, d, np.inf).min(axis=1, initial=np.inf)


def segment_phases(
    descriptors: np.ndarray, threshold: float = NOVELTY_THRESHOLD, min_length: int = MIN_PHASE_SNAPSHOTS
) -> np.ndarray:
    """(S,) behaviour phase of each snapshot, 0, 1, ... along training (bank order).

    Criterion: snapshot i shows a NEW behaviour iff `novelty`(i) > `threshold`, i.e. it lies
    farther than `threshold` (`behaviour_distances` units) from every earlier snapshot. A new phase
    starts at such a snapshot once the current phase holds at least `min_length` snapshots; novel
    snapshots among a phase's first `min_length` belong to it. So a jump in behaviour gives one
    boundary where it happens, a drift faster than the threshold gives phases of `min_length`
    snapshots (not one per snapshot), and a slow drift, each snapshot near one before it, starts
    none, however far it goes in the end.
    """
    if not threshold >= 0:  # NaN too
        raise ValueError(f"the novelty threshold must be >= 0, got {threshold}")
    if min_length < 1:
        raise ValueError(f"min_length must be positive, got {min_length}")
    phases = np.zeros(len(descriptors), np.int64)
    phase = start = 0
    for i, nov in enumerate(novelty(descriptors)):  # the first's is inf, but its phase is 0
        if nov > threshold and i - start >= min_length:
            phase, start = phase + 1, i
        phases[i] = phase
    return phases


def farthest_point_sampling(descriptors: np.ndarray, k: int, exclude: Sequence[int] = (0,)) -> np.ndarray:
    """(k,) snapshot indices that cover the behaviour space, in the order picked.

    Greedy: each pick is the snapshot farthest (`behaviour_distances`) from its nearest among the
    excluded and the already picked ones, so the first is the one farthest from the excluded (by
    default index 0, a bank's initial policy), or with none excluded, from the centre of the
    descriptors. Excluded snapshots are never picked; ties go to the lower index (deterministic).
    """
    z, dims = _standardised(descriptors)
    exclude = np.asarray(exclude, np.int64)
    candidates = len(z) - len(np.unique(exclude))
    if not 0 < k <= candidates:
        raise ValueError(
            f"{k} snapshots asked of the {candidates} that can be picked "
            f"({len(z)} in the bank, {len(np.unique(exclude))} excluded)"
        )
    d = behaviour_distances(descriptors)
    nearest = d[exclude].min(axis=0) if exclude.size else np.sqrt(np.sum(z * z, axis=1) / dims)
    nearest[exclude] = -np.inf
    picks = []
    for _ in range(k):
        i = int(np.argmax(nearest))
        picks.append(i)
        nearest = np.minimum(nearest, d[i])
        nearest[picks] = -np.inf
    return np.asarray(picks, np.int64)


def pca_2d(descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((S, 2) coordinates, (2,) explained variance fractions) of the `standardise`d descriptors on
    their first two principal axes (numpy SVD). Each axis's sign puts its largest loading positive,
    so reruns do not mirror the map; an axis beyond the data's rank is 0."""
    z = standardise(descriptors)
    coords, explained = np.zeros((len(z), 2)), np.zeros(2)
    if z.size == 0 or not z.any():
        return coords, explained
    _, sv, vt = np.linalg.svd(z - z.mean(axis=0), full_matrices=False)
    for a in range(min(2, len(sv))):
        axis = vt[a] * np.sign(vt[a][np.argmax(np.abs(vt[a]))])
        coords[:, a] = z @ axis
        explained[a] = sv[a] ** 2 / np.sum(sv**2)
    return coords, explained


def interval_skill_indices(
    episodes: np.ndarray, interval: tuple[int, int], k: int, seed: int, allow_partial: bool = False
) -> np.ndarray:
    """K distinct bank positions with lo <= episode < hi, drawn uniformly (seeded), sorted: the
    skills of rhpo_mjx.py's --phase early, mid and late.

    Refuses (ValueError) a bank that ends before the interval does (unless `allow_partial`: then
    its snapshots inside the interval are used) and an interval holding fewer than K snapshots.
    """
    episodes = np.asarray(episodes)
    lo, hi = interval
    last = int(episodes.max()) if episodes.size else -1
    if last < lo or (last < hi - 1 and not allow_partial):
        raise ValueError(
            f"snapshot bank too short for the interval [{lo}, {hi}) episodes: its last snapshot is "
            f"at episode {last}; train SelMo longer, pick another --phase, or pass "
            f"--allow-partial-interval"
        )
    inside = np.flatnonzero((episodes >= lo) & (episodes < hi))
    if inside.size < k:
        raise ValueError(
            f"snapshot bank has {inside.size} snapshots in [{lo}, {hi}) episodes, --num-skills {k} needs at least {k}"
        )
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(inside, size=k, replace=False))


def auto_skill_indices(episodes: np.ndarray, descriptors: np.ndarray, k: int) -> np.ndarray:
    """K bank positions whose behaviours cover the bank's (`--phase auto`), sorted: farthest-point
    sampling of the snapshots' behaviour descriptors (`farthest_point_sampling`), the first
    pick the snapshot farthest from the initial policy, which is never picked itself (episode 0)."""
    initial = np.flatnonzero(np.asarray(episodes) == 0)
    return np.sort(farthest_point_sampling(descriptors, k, exclude=initial))
