"""rhpo_mjx.py: mixture maths, frozen skills, snapshot selection, bank refusal, a JACO smoke run, resume."""

import csv
import dataclasses
import json
import math
import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import common
from benchmarks.tb_scalars import read_scalars
import rhpo_mjx as rh
import selmo_mjx
from same_seed import assert_same_seed
from stop_signal import signal_in_iteration_3

OBS, ACT = 72, 9  # JACO
TINY_NETS = dict(
    policy_hidden=(16,), high_level_hidden=(16,), critic_hidden=(16, 16), num_action_samples=3, target_update_period=3
)


# -- mixture maths ----------------------------------------------------------------------------------
def test_mixture_log_prob_matches_hand_computation():
    a = np.array([0.3, -0.2])
    logits = np.array([0.5, -1.0])
    means = np.array([[0.0, 0.0], [1.0, -1.0]])
    stds = np.array([[1.0, 0.5], [0.2, 2.0]])
    w = np.exp(logits) / np.exp(logits).sum()

    def normal(x, m, s):
        return math.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))

    dens = [w[c] * normal(a[0], means[c, 0], stds[c, 0]) * normal(a[1], means[c, 1], stds[c, 1]) for c in range(2)]
    want = math.log(sum(dens))
    got = float(rh.mixture_log_prob(*(jnp.asarray(x, jnp.float32) for x in (a, logits, means, stds))))
    assert got == pytest.approx(want, rel=1e-5)
    # batched over leading axes too, and one component = its Gaussian
    got1 = rh.mixture_log_prob(
        jnp.asarray(a)[None], jnp.zeros((1, 1)), jnp.asarray(means[:1])[None], jnp.asarray(stds[:1])[None]
    )
    assert float(got1[0]) == pytest.approx(math.log(normal(a[0], 0, 1) * normal(a[1], 0, 0.5)), rel=1e-5)


def test_mixture_sampling_follows_categorical_weights():
    n = 20_000
    logits = jnp.log(jnp.array([0.6, 0.3, 0.1]))
    means = jnp.array([[-10.0], [0.0], [10.0]])
    stds = jnp.full((3, 1), 0.1)
    b = lambda x: jnp.broadcast_to(x, (n,) + x.shape)  # noqa: E731
    action, comp = rh.mixture_sample(jax.random.PRNGKey(0), b(logits), b(means), b(stds))
    action, comp = np.asarray(action[:, 0]), np.asarray(comp)
    frac = np.bincount(comp, minlength=3) / n
    sigma = np.sqrt(np.array([0.6, 0.3, 0.1]) * (1 - np.array([0.6, 0.3, 0.1])) / n)
    assert np.all(np.abs(frac - [0.6, 0.3, 0.1]) < 4 * sigma), frac
    # each action comes from the component drawn for it
    assert np.all(np.abs(action - np.asarray(means)[comp, 0]) < 1.0)
    np.testing.assert_allclose(np.std(action[comp == 1]), 0.1, rtol=0.05)


def test_deterministic_actions():
    logits = jnp.array([0.0, 2.0])
    means = jnp.array([[0.5, -0.5], [-0.2, 3.0]])
    np.testing.assert_allclose(rh.deterministic_action(logits, means, None, "argmax_component"), [-0.2, 1.0])
    w = np.exp([0.0, 2.0]) / np.exp([0.0, 2.0]).sum()
    np.testing.assert_allclose(
        rh.deterministic_action(logits, means, None, "mixture_mean"), np.clip(w @ np.asarray(means), -1, 1), rtol=1e-6
    )


# -- learner on a synthetic replay: only the trainable parts move -------------------------------------
def _random_snapshots(k, seed=0, hidden=(16,)):
    pol = selmo_mjx.Policy(ACT, hidden)
    keys = jax.random.split(jax.random.PRNGKey(seed), k)
    params = [pol.init(kk, jnp.zeros((OBS,))) for kk in keys]
    # give the snapshots distinct, non-trivial means (selmo's head starts at ~0)
    params = [jax.tree.map(lambda x, i=i: x + 0.05 * (i + 1), p) for i, p in enumerate(params)]
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *params)


def _spec(k):
    bounds = (tuple([-1.0] * OBS), tuple([1.0] * OBS))
    return rh.Spec(OBS, ACT, *bounds, k, *bounds, 0.7, 1e-6, (), 400)


@pytest.mark.parametrize("k", [2, 0])
def test_learner_updates_only_trainable_parts(k):
    args = rh.Args(traj_len=4, batch_size=4, replay_size=8, learning_starts=1, max_samples_per_traj=1000, **TINY_NETS)
    spec = _spec(k)
    nets = rh.make_nets(args, spec)
    policy_tx, critic_tx, dual_tx = rh.make_optimizers(args)
    params, critic, duals = rh.init_learner_params(args, spec, nets, jax.random.PRNGKey(1))
    frozen = jax.tree.map(jnp.asarray, _random_snapshots(k)) if k else None
    kk = jax.random.split(jax.random.PRNGKey(2), 4)
    T = args.traj_len
    example = dict(
        obs=jnp.zeros((T, OBS)),
        action=jnp.zeros((T, ACT)),
        logp=jnp.zeros((T,)),
        next_obs=jnp.zeros((T, OBS)),
        reward=jnp.zeros((T,)),
        terminal=jnp.zeros((T,)),
        done=jnp.zeros((T,)),
        component=jnp.zeros((T,), jnp.int32),
    )
    obs = jax.random.uniform(kk[0], (8, T + 1, OBS), minval=-1, maxval=1)
    action = jnp.clip(jax.random.normal(kk[1], (8, T, ACT)) * 0.5, -1, 1)
    items = dict(
        obs=obs[:, :-1],
        action=action,
        logp=jnp.full((8, T), -5.0),
        next_obs=obs[:, 1:],
        reward=(action[..., 0] > 0).astype(jnp.float32),
        terminal=jnp.zeros((8, T)),
        done=jnp.zeros((8, T)).at[:, -1].set(1.0),
        component=jnp.zeros((8, T), jnp.int32),
    )
    replay = rh.replay_insert(rh.replay_init(8, example), items)
    ts = rh.TrainState(
        None,
        jnp.zeros(()),
        params,
        params,
        critic,
        critic,
        frozen,
        policy_tx.init(params),
        critic_tx.init(critic),
        duals,
        dual_tx.init(duals),
        replay,
        jnp.zeros((), jnp.int32),
        jax.random.PRNGKey(3),
    )
    frozen_before = jax.device_get(frozen)
    step = rh.make_learner_step(args, spec, nets)
    ts2, (ok, stats) = jax.jit(lambda ts: jax.lax.scan(step, ts, jax.random.split(jax.random.PRNGKey(4), 10)))(ts)
    assert bool(np.all(ok)) and int(ts2.learner_steps) == 10
    assert all(np.all(np.isfinite(np.asarray(v))) for v in stats.values())
    for x, y in zip(jax.tree.leaves(frozen_before), jax.tree.leaves(ts2.frozen)):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, np.asarray(y))  # bit-identical
    # the trainable component, the critic, and (with skills) the high level did move
    moved = lambda a, b: any(
        not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )
    assert moved(params["comp"], ts2.params["comp"]) and moved(critic, ts2.critic_params)
    assert moved(params["high"], ts2.params["high"]) == (k > 0)
    # targets copied every 3 steps: after 10 steps they hold step 9's params, not the latest
    assert moved(ts2.params["comp"], ts2.target_params["comp"])
    # optimiser state covers exactly the trainable tree (frozen params are not in it)
    n_trainable = len(jax.tree.leaves(params))
    assert len(jax.tree.leaves(ts2.policy_opt)) == 2 * n_trainable + 1  # adam mu, nu, count (+ clip: none)
    if k:
        w = np.asarray([stats[f"mixture/weight_skill{c}"][-1] for c in (1, 2)] + [stats["mixture/weight_task"][-1]])
        assert np.isclose(w.sum(), 1.0, atol=1e-5)
        assert float(np.max(stats["mpo/kl_categorical_rel"])) > 0.0


def test_replay_fifo_and_sample_cap():
    ex = dict(x=jnp.zeros((2,)))
    r = rh.replay_init(4, ex)
    r = rh.replay_insert(r, dict(x=jnp.arange(6, dtype=jnp.float32)[:, None].repeat(2, 1)))
    assert int(r.size) == 4 and int(r.ptr) == 2
    np.testing.assert_array_equal(np.asarray(r.data["x"][:, 0]), [4, 5, 2, 3])  # oldest (0, 1) evicted
    r = r._replace(count=jnp.array([32, 0, 31, 32]))
    idx, ok = rh.replay_sample(r, jax.random.PRNGKey(0), 2, 32)
    assert bool(ok) and sorted(np.asarray(idx).tolist()) == [1, 2]
    _, ok = rh.replay_sample(r, jax.random.PRNGKey(0), 3, 32)
    assert not bool(ok)


# -- snapshot selection and banks ---------------------------------------------------------------------
def test_interval_sampling():
    episodes = np.arange(0, 3001, 100)
    picks = set()
    for seed in range(6):
        idx = common.interval_skill_indices(episodes, (1000, 2000), 5, seed)
        assert len(set(idx.tolist())) == 5 and np.all(np.diff(idx) > 0)
        assert np.all((episodes[idx] >= 1000) & (episodes[idx] < 2000))
        picks.add(tuple(idx))
        np.testing.assert_array_equal(idx, common.interval_skill_indices(episodes, (1000, 2000), 5, seed))  # seeded
    assert len(picks) > 1
    with pytest.raises(ValueError, match="too short"):
        common.interval_skill_indices(episodes, (2000, 4000), 5, 0)
    with pytest.raises(ValueError, match="too short"):
        common.interval_skill_indices(episodes, (5000, 6000), 5, 0, allow_partial=True)
    assert len(common.interval_skill_indices(episodes, (2000, 4000), 5, 0, allow_partial=True)) == 5
    with pytest.raises(ValueError, match="3 snapshots in"):
        common.interval_skill_indices(episodes, (2500, 2800), 5, 0)


def _write_bank(path, env="jaco", n=31, spacing=100):
    low, high = -np.ones(OBS), np.ones(OBS)
    common.bank_create(
        str(path), env, (low, high), {"policy_init_scale": 0.7, "policy_min_scale": 1e-6}, version="test"
    )
    common.bank_append(str(path), _random_snapshots(n), [i * spacing for i in range(n)], [float(i) for i in range(n)])
    return str(path)


@pytest.fixture(scope="module")
def bank(tmp_path_factory):
    return _write_bank(tmp_path_factory.mktemp("selmo_run") / "bank")


def test_load_skills_from_bank_and_run_dir(bank):
    args = rh.Args(bank=os.path.dirname(bank), phase="early", early=(0, 1000), num_skills=3, seed=4)
    skills = rh.load_skills(args, OBS, ACT)  # a run directory resolves to its bank/
    assert skills.num == 3 and all(0 <= e < 1000 for e in skills.episodes)
    full = common.load_bank(bank)
    for x, y in zip(jax.tree.leaves(skills.params), jax.tree.leaves(full.params)):
        np.testing.assert_array_equal(x, y[list(skills.indices)])
    assert (
        rh.load_skills(dataclasses.replace(args, bank=os.path.join(bank, "manifest.json")), OBS, ACT).indices
        == skills.indices
    )
    assert rh.load_skills(dataclasses.replace(args, phase="none"), OBS, ACT).num == 0
    with pytest.raises(ValueError, match="needs --bank"):
        rh.load_skills(dataclasses.replace(args, bank=None), OBS, ACT)
    with pytest.raises(ValueError, match="actions 9"):
        rh.load_skills(args, OBS, ACT + 1)


def test_the_committed_jaco_bank_gives_five_skills_per_phase():
    # docs/jaco_bank is Fig 5's input (RESULTS.md, section 2): every phase must find its 5 skills,
    # and each skill must give finite, distinct actions on JACO observations.
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "jaco_bank")
    obs = np.random.default_rng(0).uniform(-1, 1, (4, OBS)).astype(np.float32)
    for phase in ("early", "mid", "late"):
        skills = rh.load_skills(rh.Args(bank=root, phase=phase), OBS, ACT)
        lo, hi = getattr(rh.Args(), phase)
        assert skills.num == 5 and all(lo <= e <= hi for e in skills.episodes), (phase, skills.episodes)
        bounds = (jnp.asarray(skills.obs_low), jnp.asarray(skills.obs_high))
        means = []
        for k in range(skills.num):
            params = jax.tree.map(lambda x: x[k], skills.params)
            mean, std = rh.snapshot_apply(params, obs, bounds, skills.init_scale, skills.min_scale)
            assert mean.shape == (4, ACT) and np.all(np.isfinite(mean)) and np.all(std > 0)
            means.append(np.asarray(mean))
        assert min(np.abs(a - b).max() for i, a in enumerate(means) for b in means[i + 1 :]) > 1e-3


def _planted_behaviours(labels, seed=0):
    """Behaviour descriptors of snapshots in planted clusters, one per label (0: the initial policy's)."""
    centres = 3.0 * np.eye(6)[: max(labels) + 1]
    return centres[labels] + np.random.default_rng(seed).normal(0.0, 0.1, (len(labels), 6))


def _write_behaviour(run_dir, episodes, descriptors):
    """The behaviour.csv that selmo_mjx.py's evaluation writes beside a run's bank."""
    common.write_behaviour_csv(
        os.path.join(run_dir, common.BEHAVIOUR_CSV),
        episodes,
        descriptors,
        [f"f{i}_mean" for i in range(descriptors.shape[1])],
        common.segment_phases(descriptors),
        common.novelty(descriptors),
    )


def test_auto_phase_picks_one_skill_per_planted_behaviour(tmp_path, capsys, monkeypatch):
    run = tmp_path / "selmo_run"
    _write_bank(run / "bank", n=13)
    labels = np.r_[0, np.tile([1, 2, 3, 4], 3)]  # four behaviours, each recurring along training
    descriptors = _planted_behaviours(labels)
    _write_behaviour(run, np.arange(13) * 100, descriptors)
    args = rh.Args(bank=str(run), phase="auto", num_skills=4)
    skills = rh.load_skills(args, OBS, ACT)
    assert 0 not in skills.indices and sorted(labels[list(skills.indices)]) == [1, 2, 3, 4]
    assert list(skills.indices) == sorted(skills.indices) and skills.episodes == tuple(100 * i for i in skills.indices)
    assert capsys.readouterr().err == ""  # read from behaviour.csv: nothing evaluated

    # Without a behaviour.csv of these snapshots the bank is evaluated (here a stand-in), in one line each.
    calls = []

    def evaluate(env, policy_fn, params, key, num_rollouts, snapshot_chunk=None):
        calls.append((len(jax.tree.leaves(params)[0]), num_rollouts, env.task_names))
        return {"behaviour": descriptors}

    monkeypatch.setattr(common.evaluate, "evaluate_policies", evaluate)  # what common.bank_behaviour calls
    _write_behaviour(run, np.arange(13) * 50, descriptors)  # another bank's episodes
    assert rh.load_skills(args, OBS, ACT).indices == skills.indices
    os.remove(run / common.BEHAVIOUR_CSV)
    assert rh.load_skills(args, OBS, ACT).indices == skills.indices
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and err[0].endswith(
        "selmo_run/behaviour.csv holds other snapshots: evaluating 13 snapshots x "
        "20 rollouts for their behaviour (selmo_mjx.py --evaluate RUN writes it for reuse)"
    )
    assert "behaviour.csv not found: evaluating 13 snapshots" in err[1]
    assert [c[:2] for c in calls] == [(13, 20)] * 2 and "lift_red" in calls[0][2]
    with pytest.raises(ValueError, match="12 snapshots besides the initial policy, --num-skills 13 needs at least 13"):
        rh.load_skills(dataclasses.replace(args, num_skills=13), OBS, ACT)
    assert len(calls) == 2  # refused before evaluating
    with pytest.raises(ValueError, match="--phase auto needs --bank"):
        rh.load_skills(dataclasses.replace(args, bank=None), OBS, ACT)


def test_wrong_env_and_damaged_bank_refused(tmp_path, capsys):
    op3 = _write_bank(tmp_path / "op3_bank", env="op3", n=3)
    with pytest.raises(ValueError, match="'op3'"):
        rh.load_skills(rh.Args(bank=op3, phase="early", num_skills=2), OBS, ACT)
    damaged = _write_bank(tmp_path / "damaged", n=3)
    chunk = [f for f in os.listdir(damaged) if f.startswith("chunk_")][0]
    with open(os.path.join(damaged, chunk), "r+b") as f:
        f.seek(10)
        f.write(b"\x00\x01\x02")
    with pytest.raises(ValueError, match="damaged"):
        rh.load_skills(rh.Args(bank=damaged, phase="early", num_skills=2), OBS, ACT)
    # the CLI turns it into one line
    with pytest.raises(SystemExit) as e:
        rh.main(["--bank", op3, "--phase", "early", "--num-skills", "2", "--run-root", str(tmp_path)])
    msg = str(e.value)
    assert msg.startswith("rhpo_mjx.py: error:") and "op3" in msg and "\n" not in msg


def test_bad_seed_counts_refused_before_a_run_dir_is_made(tmp_path):
    for argv, match in [
        (["--num-seeds", "0"], "--num-seeds must be positive"),
        (["--num-seeds", "2", "--track"], "use --num-seeds 1 with --track"),
        (["--checkpoint-every-s", "-5"], "--checkpoint-every-s must be >= 0, got -5.0"),
    ]:
        with pytest.raises(SystemExit, match=match):
            rh.main(["--phase", "none", "--run-root", str(tmp_path), *argv])
    assert os.listdir(tmp_path) == []


def test_resume_of_a_run_without_a_checkpoint_says_what_happened(tmp_path):
    for stage in ("no folder", "an unfinished save"):
        with pytest.raises(
            ValueError,
            match="holds no complete checkpoint: the run stopped before it wrote its first "
            "one .* run the rhpo_mjx.py command again without --resume",
        ):
            common.restore_checkpoint(str(tmp_path), None, "rhpo_mjx.py")
        (tmp_path / "checkpoints" / "25.orbax-checkpoint-tmp-1").mkdir(parents=True, exist_ok=True)


# -- JACO smoke run and resume ------------------------------------------------------------------------
def _tiny(tmp_path, bank, **kw):
    base = dict(
        env="jaco",
        task="lift_red",
        bank=bank,
        phase="early",
        early=(0, 1000),
        num_skills=2,
        run_root=str(tmp_path),
        episode_length=8,
        num_envs=2,
        traj_len=4,
        replay_size=16,
        batch_size=2,
        samples_per_insert=2.0,
        learning_starts=2,
        total_env_steps=32,
        eval_every=16,
        eval_rollouts=2,
        checkpoint_every=1,
        **TINY_NETS,
    )
    base.update(kw)
    return rh.Args(**base)


def _final_state(run_dir):
    """The latest checkpoint of one seed's run directory, without the leading seed axis (of size 1)."""
    args = common.read_run_config(run_dir, rh.Args, "rhpo_mjx.py")  # the config a resume of it runs
    env = common.make_env(args)
    skills = rh.load_skills(args, OBS, ACT)
    learner = rh.get_learner(args, rh.make_spec(args, env, skills))[1]
    template = learner.init(jax.random.PRNGKey(0)[None], rh.stack_skills([skills]))
    state, host = common.restore_checkpoint(run_dir, template, "rhpo_mjx.py")
    return (
        jax.tree.map(lambda x: x[0], state._replace(env_state=None))._replace(env_state=state.env_state),
        host,
    ), skills


@pytest.fixture(scope="module")
def full_run(tmp_path_factory, bank):
    """Seeds 1 and 2 trained side by side in one process (--num-seeds 2)."""
    args = _tiny(tmp_path_factory.mktemp("full"), bank, exp_name="full", num_seeds=2)
    return args, rh.train(args, progress=False)


def test_smoke_run_writes_learning_curve(full_run):
    args, run_dir = full_run
    assert os.path.basename(run_dir).startswith("jaco__full__1__")
    seed2_dir = run_dir.replace("__full__1__", "__full__2__")
    for seed, d in [(1, run_dir), (2, seed2_dir)]:  # each seed's directory is a one-seed run's
        with open(os.path.join(d, "config.json")) as f:
            config = json.load(f)
        assert (config["seed"], config["num_seeds"]) == (seed, 1)
    with open(os.path.join(run_dir, "learning_curve.csv")) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["env_steps", "episodes", "eval_return_mean", "eval_return_std", "wall_time"]
    assert [int(r["env_steps"]) for r in rows] == [8, 16, 32]  # after iteration 1, each multiple of 16 env steps, last
    assert [int(r["episodes"]) for r in rows] == [0, 2, 4]  # 2 envs x 8-step episodes, 8 steps per iteration
    assert all(math.isfinite(float(r["eval_return_mean"])) for r in rows)
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run_dir))
    with open(os.path.join(run_dir, "skills.json")) as f:
        meta = json.load(f)
    assert len(meta["indices"]) == 2 and all(0 <= e < 1000 for e in meta["episodes"])

    (state, host), skills = _final_state(run_dir)
    assert host["iteration"] == 4 and host["env_steps"] == 32
    # frozen components bit-identical to the bank's snapshots after all updates
    for x, y in zip(jax.tree.leaves(skills.params), jax.tree.leaves(state.frozen)):
        np.testing.assert_array_equal(x, np.asarray(y))
    assert int(state.learner_steps) == 2 * 4  # K = 2 per iteration, replay never starved (learning_starts 2)
    done = np.asarray(state.replay.data["done"])[:8]
    # 8-step episodes, 4-step segments: every second segment ends with a truncation, never a termination
    assert sorted(done[:, -1].tolist()) == [0] * 4 + [1] * 4 and np.all(done[:, :-1] == 0)
    assert np.all(np.asarray(state.replay.data["terminal"]) == 0)
    comp = np.asarray(state.replay.data["component"])[:8]
    assert set(comp.ravel()) <= {0, 1, 2}
    logp = np.asarray(state.replay.data["logp"])[:8]
    assert np.all(np.isfinite(logp)) and np.all(logp < 20)

    # seed 2 ran with its own draw of skills, its own replay, and wrote its own learning curve
    (state2, host2), skills2 = _final_state(seed2_dir)
    assert skills2.indices != skills.indices
    for x, y in zip(jax.tree.leaves(skills2.params), jax.tree.leaves(state2.frozen)):
        np.testing.assert_array_equal(x, np.asarray(y))
    assert not np.array_equal(np.asarray(state.replay.data["action"]), np.asarray(state2.replay.data["action"]))
    assert [r["env_steps"] for r in host2["rows"]] == [8, 16, 32] and host2["episodes"] == 4
    assert os.path.exists(os.path.join(seed2_dir, "learning_curve.csv"))


@pytest.fixture(scope="module")
def alone(tmp_path_factory, bank):
    """Seed 1 alone, 4 iterations."""
    return rh.train(_tiny(tmp_path_factory.mktemp("alone"), bank, exp_name="alone"), progress=False)


def test_resume_equals_uninterrupted_and_seed_one_of_two_equals_its_own_run(full_run, alone, tmp_path, bank, capsys):
    """Seed 1 alone, stopped halfway and resumed, ends exactly where seed 1 alone uninterrupted
    ends; seed 1 of the two-seed process collected the same data and counts (see assert_same_seed)."""
    args, pair_dir = full_run
    first = rh.train(_tiny(tmp_path, bank, exp_name="part", total_env_steps=16), progress=False)
    assert rh.parse_args(["--resume", first]).total_env_steps == 16  # not given: the run's own
    assert (
        rh.parse_args(["--resume", first, "--checkpoint-every", "25"]).checkpoint_every == 25
    )  # given, at its default
    resumed = rh.train(rh.parse_args(["--resume", first, "--total-env-steps", "32"]), progress=False)
    assert resumed == first
    capsys.readouterr()
    rh.train(rh.parse_args(["--resume", first]), progress=False)  # --total-env-steps 32 held: nothing to do
    assert (
        capsys.readouterr().err.splitlines()[-1]
        == "1 seed(s) x 2 envs x T=4, 2 learner steps per seed and iteration, 4 iterations"
    )
    (a, host_a), _ = _final_state(alone)
    (b, host_b), _ = _final_state(resumed)
    (c, host_c), _ = _final_state(pair_dir)
    assert host_b["iteration"] == 4 and host_b["episodes"] == host_a["episodes"] == host_c["episodes"]
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert_same_seed(a, c, skip_floats_under=(".params", ".target_params", "critic_params", "_opt", ".duals"))
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]  # noqa: E731
    assert strip(host_a["rows"]) == strip(host_b["rows"])
    assert [r["episodes"] for r in host_c["rows"]] == [r["episodes"] for r in host_a["rows"]]


def test_a_signal_stops_with_a_checkpoint_and_a_kill_after_one_leaves_no_hole(
    alone, tmp_path, bank, monkeypatch, capsys
):
    """SIGINT in iteration 3: the run finishes it, checkpoints, says so in one line and exits with
    130; resumed it ends bit-exactly where `alone` does. A copy taken right after the checkpoint of
    iteration 2 (what a kill -9 there leaves), resumed, has curves without a hole."""
    killed = str(tmp_path / "killed")
    signal_in_iteration_3(monkeypatch, signal.SIGINT, killed)
    argv = [
        w
        for k, v in dataclasses.asdict(_tiny(tmp_path, bank, exp_name="sig")).items()
        if v != getattr(rh.Args(), k)
        for w in common.flag_text(k, v).split()
    ]
    with pytest.raises(SystemExit) as e:
        rh.main(argv)
    monkeypatch.undo()
    (run,) = [os.path.join(tmp_path, d) for d in os.listdir(tmp_path) if d.startswith("jaco__sig__1__")]
    err = [line.split("\r")[-1] for line in capsys.readouterr().err.splitlines()]
    assert (
        e.value.code == 130
        and sum(line.startswith("SIGINT: the run stops after the iteration in flight") for line in err) == 1
    )
    assert (
        err[-1]
        == f"rhpo_mjx.py: stopped by SIGINT at iteration 3, with its checkpoint; continue with: python rhpo_mjx.py --resume {run}"
    )
    (a, host_a), _ = _final_state(alone)
    every_step = [t for t, v in read_scalars(alone).items() if v["steps"] == [8, 16, 24, 32]]
    assert "charts/episodes" in every_step
    for d in (run, killed):
        rh.train(rh.parse_args(["--resume", d]), progress=False)
        (b, host_b), _ = _final_state(d)
        assert host_b["iteration"] == 4
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        curves = read_scalars(d)
        assert {t: curves[t]["steps"] for t in every_step} == {t: [8, 16, 24, 32] for t in every_step}, d


def test_flags_a_run_ignores_are_named(tmp_path, capsys, monkeypatch):
    assert rh.ignored(rh.Args(phase="none", bank="runs/x", num_skills=3)) == [
        "--bank runs/x is ignored: --phase none uses no skills",
        "--num-skills 3 is ignored: --phase none uses no skills",
    ]
    assert rh.ignored(rh.Args(phase="early", mid=(1, 2), replay_size=500)) == [
        "--mid 1 2 is ignored: --phase early draws from --early",
        "--learning-starts 1000 exceeds --replay-size 500: the learner starts once the replay is full",
    ]
    assert rh.ignored(rh.Args(bank="runs/x")) == []
    # on the command line, before anything is built (here the env, which does not exist), every flag
    # given, even at its default value
    with pytest.raises(SystemExit, match="unknown env 'op4'"):
        rh.main(
            ["--phase", "none", "--bank", "runs/x", "--num-skills", "5", "--env", "op4", "--run-root", str(tmp_path)]
        )
    assert capsys.readouterr().err.splitlines()[:2] == [
        "rhpo_mjx.py: --bank runs/x is ignored: --phase none uses no skills",
        "rhpo_mjx.py: --num-skills 5 is ignored: --phase none uses no skills",
    ]
    # a resume's checks answer before anything is built
    monkeypatch.setattr(rh, "get_learner", lambda *a: pytest.fail("built before the resume checks"))
    run = tmp_path / "no_checkpoint"
    run.mkdir()
    common.write_run_config(str(run), rh.Args(phase="none", exp_name="rhpo_none"))
    with pytest.raises(SystemExit, match="holds no complete checkpoint"):
        rh.main(["--resume", str(run)])
    assert os.listdir(run) == ["config.json"]


def test_auto_run_records_its_skills_as_the_other_phases_do(tmp_path, capsys):
    """A tiny --phase auto run (the compiled functions of the one-seed runs above serve it): the
    chosen bank positions and their episodes go to skills.json, the config and the log."""
    run = tmp_path / "selmo_run"
    _write_bank(run / "bank", n=7)
    labels = np.array([0, 1, 1, 2, 2, 1, 2])
    _write_behaviour(run, np.arange(7) * 100, _planted_behaviours(labels))
    run_dir = rh.train(_tiny(tmp_path, str(run), phase="auto"), progress=False)
    assert os.path.basename(run_dir).startswith("jaco__rhpo_auto__1__")
    with open(os.path.join(run_dir, "skills.json")) as f:
        meta = json.load(f)
    with open(os.path.join(run_dir, "config.json")) as f:
        assert json.load(f)["phase"] == "auto"
    assert meta["phase"] == "auto" and meta["interval"] is None
    assert sorted(labels[meta["indices"]]) == [1, 2] and meta["episodes"] == [100 * i for i in meta["indices"]]
    assert f"phase auto, skills at episodes {meta['episodes']}" in capsys.readouterr().err
