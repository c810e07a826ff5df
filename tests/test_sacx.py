"""sacx_mjx.py: Retrace by hand, the scheduler, per-intention critics, a JACO smoke run, resume."""

import csv
import dataclasses
import glob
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
import sacx_mjx as sx
from same_seed import assert_same_seed
from stop_signal import signal_in_iteration_3


# -- Retrace ---------------------------------------------------------------------------------------
def _retrace(r, q, v, log_rhos, terminal, done, discount=0.9, lam=1.0):
    """SAC-X's critic target as its learner forms it: SelMo's Retrace with c = lam min(1, pi/mu)."""
    r, q, v, log_rhos, terminal, done = (jnp.asarray(x, jnp.float32) for x in (r, q, v, log_rhos, terminal, done))
    c = sx.trace_coefficients(log_rhos, lam)
    return np.asarray(sx.retrace_targets(r, terminal, done, q, v, c, discount))


R, Q, V = [1.0, 2.0, 3.0], [0.5, 1.0, 1.5], [0.2, 0.4, 0.6]


def test_retrace_truncated_trace():
    # pi/mu = 0.1 at t=1 (trace cut to 0.1) and 2 at t=2 (clipped to 1).
    g = _retrace(R, Q, V, [0.0, math.log(0.1), math.log(2.0)], [0, 0, 0], [0, 0, 0])
    g2 = 3 + 0.9 * 0.6  # last step: bootstrap from E_pi Q(s'_2)
    g1 = 2 + 0.9 * (0.4 + 1.0 * (g2 - 1.5))
    g0 = 1 + 0.9 * (0.2 + 0.1 * (g1 - 1.0))
    np.testing.assert_allclose(g, [g0, g1, g2], rtol=1e-6)
    np.testing.assert_allclose(g, [1.46764, 4.196, 3.54], rtol=1e-6)
    # lambda scales the trace
    g_half = _retrace(R, Q, V, [0.0, 0.0, 0.0], [0, 0, 0], [0, 0, 0], lam=0.5)
    g1h = 2 + 0.9 * (0.4 + 0.5 * (g2 - 1.5))
    np.testing.assert_allclose(g_half, [1 + 0.9 * (0.2 + 0.5 * (g1h - 1.0)), g1h, g2], rtol=1e-6)


def test_retrace_termination_and_truncation():
    zeros = [0.0, 0.0, 0.0]
    # termination at t=1: no bootstrap there, and t=2 (a new episode) does not leak into t=1.
    g = _retrace(R, Q, V, zeros, [0, 1, 0], [0, 1, 0])
    np.testing.assert_allclose(g, [1 + 0.9 * (0.2 + (2.0 - 1.0)), 2.0, 3.54], rtol=1e-6)
    np.testing.assert_allclose(g, [2.08, 2.0, 3.54], rtol=1e-6)
    # time-limit truncation at t=1: bootstrap from E_pi Q at the true next state, trace cut.
    g = _retrace(R, Q, V, zeros, [0, 0, 0], [0, 1, 0])
    g1 = 2 + 0.9 * 0.4
    np.testing.assert_allclose(g, [1 + 0.9 * (0.2 + (g1 - 1.0)), g1, 3.54], rtol=1e-6)
    np.testing.assert_allclose(g, [2.404, 2.36, 3.54], rtol=1e-6)


def test_bootstrap_states_use_the_true_next_state():
    obs = np.arange(1, 5, dtype=np.float32).reshape(1, 4, 1)  # s_0..s_3; s_2 starts a new episode
    next_obs = np.array([[[2], [-9], [4], [-5]]], np.float32)  # s'_1 = -9 (before reset), s'_3 = -5
    x = np.asarray(sx.bootstrap_states(jnp.asarray(obs), jnp.asarray(next_obs), jnp.asarray([[0, 1, 0, 0]])))
    np.testing.assert_array_equal(x[0, :, 0], [1, 2, -9, 4, -5])
    np.testing.assert_array_equal(x[:, 1:], next_obs)  # x_{t+1} = s'_t for every t


# -- scheduler -------------------------------------------------------------------------------------
def _spec(n_intentions=3, episode_length=20):
    return sx.Spec(obs_dim=3, action_dim=2, intentions=tuple("abcd"[:n_intentions]), episode_length=episode_length)


@pytest.mark.parametrize("schedule", ["sacu", "sacq"])
def test_scheduler_switches_at_period_boundaries(schedule):
    args = sx.Args(schedule=schedule, schedule_period=5)
    spec, n = _spec(), 64
    sched = sx.init_scheduler(args, spec, n)
    choose = jax.jit(lambda s, k: sx.schedule_choose(s, k, args, spec.num_intentions))
    observe = jax.jit(lambda s, slot, r, d: sx.schedule_observe(s, slot, r, d, args))
    rng = np.random.default_rng(0)
    prev, seen, switches = None, set(), 0
    for t in range(60):
        ep_step = np.asarray(sched["ep_step"])
        sched, slot = choose(sched, jax.random.PRNGKey(t))
        cur = np.asarray(sched["intention"])
        assert np.array_equal(np.asarray(slot), np.minimum(ep_step // 5, 3))
        if prev is not None:
            changed = cur != prev
            assert np.all(ep_step[changed] % 5 == 0), "an intention changed inside a period"
            switches += changed.sum()
        seen |= set(cur.tolist())
        prev = cur
        # episodes end at the time limit (20) or early at random (as terminations do)
        done = (ep_step + 1 >= 20) | (rng.random(n) < 0.05)
        sched = observe(sched, slot, jnp.zeros(n), jnp.asarray(done, jnp.float32))
    assert seen == {0, 1, 2}
    assert switches > 100  # it does switch


def test_sacq_table_learns_the_useful_intention():
    args = sx.Args(schedule="sacq", schedule_period=5, sacq_temperature=0.5, sacq_epsilon=0.0, sacq_lr=0.2)
    spec, n = _spec(episode_length=10), 32
    sched = sx.init_scheduler(args, spec, n)

    @jax.jit
    def step(sched, key):
        sched, slot = sx.schedule_choose(sched, key, args, spec.num_intentions)
        main_reward = (sched["intention"] == 1).astype(jnp.float32)  # only intention 1 helps the main task
        done = (sched["ep_step"] + 1 >= 10).astype(jnp.float32)
        return sx.schedule_observe(sched, slot, main_reward, done, args), sched["intention"]

    picks = []
    for t in range(200):
        sched, intention = step(sched, jax.random.PRNGKey(t))
        picks.append(np.asarray(intention))
    table = np.asarray(sched["q_table"])
    assert np.all(np.argmax(table, axis=1) == 1), table
    # last slot: return-to-go of a 5-step slot with reward 1 per step
    np.testing.assert_allclose(table[1, 1], 5.0, atol=0.5)
    assert np.mean(np.concatenate(picks[-20:]) == 1) > 0.8


# -- per-intention critics -------------------------------------------------------------------------
def test_each_q_head_learns_its_own_reward():
    args = sx.Args(
        discount=0.5,
        traj_len=4,
        batch_size=8,
        num_action_samples=4,
        target_update_period=10,
        policy_torso=(32,),
        policy_head=16,
        critic_torso=(64, 64),
        critic_head=32,
        critic_lr=1e-3,
    )
    spec = _spec(n_intentions=3)
    bounds = (-np.ones(3, np.float32), np.ones(3, np.float32))
    update = sx.make_learner_update(args, spec, sx.normaliser(bounds))
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    b, t = 16, args.traj_len
    obs = jax.random.uniform(k[0], (b, t + 1, 3), minval=-1, maxval=1)
    action = jax.random.normal(k[1], (b, t, 2)) * 0.5
    reward = jnp.stack([jnp.zeros((b, t)), jnp.ones((b, t)), jax.random.uniform(k[2], (b, t))], axis=-1)
    replay = {
        "data": {
            "obs": obs[:, :-1],
            "next_obs": obs[:, 1:],
            "action": action,
            "reward": reward,
            "terminal": jnp.zeros((b, t)),
            "done": jnp.zeros((b, t)),
            "logp_mu": sx.gaussian_log_prob(action, 0.0, 0.5),
            "intention": jnp.zeros((b, t), jnp.int32),
        },
        "pos": jnp.zeros((), jnp.int32),
        "size": jnp.asarray(b, jnp.int32),
    }

    @jax.jit
    def train(mpo, key):
        def body(mpo, key):
            k1, k2 = jax.random.split(key)
            return update(mpo, sx.replay_sample(replay, k1, args.batch_size), k2)

        return jax.lax.scan(body, mpo, jax.random.split(key, 300))

    mpo, metrics = train(sx.init_mpo(k[3], args, spec), jax.random.PRNGKey(1))
    last = {name: float(v[-20:].mean()) for name, v in metrics.items()}
    # head "a" sees reward 0 everywhere: its targets and values go to 0; "b" sees 1: value 1/(1-0.5)
    assert abs(last["retrace_target/a"]) < 0.1 and abs(last["q/a"]) < 0.1, last
    assert last["retrace_target/b"] > 1.5 and last["q/b"] > 1.5, last
    assert 0.4 < last["retrace_target/c"] < 1.6, last
    assert all(np.all(np.isfinite(v)) for v in metrics.values())


# -- JACO smoke run and resume ---------------------------------------------------------------------
def _tiny(tmp_path, **kw):
    base = dict(
        env="jaco",
        task="lift_red",
        aux=("reach_red", "move_red"),
        run_root=str(tmp_path),
        num_envs=2,
        traj_len=5,
        episode_length=10,
        replay_size=16,
        batch_size=2,
        learner_steps=2,
        learning_starts=4,
        total_env_steps=40,
        schedule_period=5,
        eval_rollouts=2,
        eval_every=20,
        checkpoint_every=1,
        policy_torso=(16,),
        policy_head=8,
        critic_torso=(16,),
        critic_head=8,
        num_action_samples=3,
        target_update_period=3,
    )
    base.update(kw)
    return sx.Args(**base)


def _state(run_dir):
    """The checkpoint of one seed's run directory, without the leading seed axis (of size 1)."""
    args = common.read_run_config(run_dir, sx.Args, "sacx_mjx.py")
    learner = sx.get_learner(args)[1]
    state, meta = common.restore_checkpoint(run_dir, learner.init(jax.random.PRNGKey(0)[None]), "sacx_mjx.py")
    return {**jax.tree.map(lambda x: x[0], {k: v for k, v in state.items() if k != "env"}), "env": state["env"]}, meta


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """Seeds 1 and 2 trained side by side in one process (--num-seeds 2)."""
    args = _tiny(tmp_path_factory.mktemp("full"), exp_name="full", num_seeds=2)
    return args, sx.train(args)


def test_smoke_run_writes_learning_curve_csv(full_run):
    args, run_dir = full_run
    assert os.path.basename(run_dir).startswith("jaco__full__1__")
    with open(os.path.join(run_dir, "learning_curve.csv")) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["env_steps", "episodes", "eval_return_mean", "eval_return_std", "wall_time"]
    assert [int(r["env_steps"]) for r in rows] == [10, 20, 40]  # first iteration, each multiple of 20, last
    assert [int(r["episodes"]) for r in rows] == [0, 2, 4]  # 2 envs x (10-step episodes)
    assert all(math.isfinite(float(r["eval_return_mean"])) for r in rows)
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(run_dir))

    state, meta = _state(run_dir)
    assert meta["iteration"] == 4 and meta["env_steps"] == 40
    assert common.read_run_config(run_dir, sx.Args, "sacx_mjx.py").num_seeds == 1  # each seed's is a one-seed run
    data = state["replay"]["data"]
    assert int(state["replay"]["size"]) == 8
    intention = np.asarray(data["intention"])
    # one intention per 5-step period (= one segment here), and every reward is stored
    assert np.all(intention == intention[:, :1]) and set(intention.ravel()) <= {0, 1, 2}
    assert data["reward"].shape == (16, 5, 3)
    # 10-step episodes: every second segment ends in a time-limit truncation, never a termination
    done = np.asarray(data["done"])[:8]
    assert np.all(done[:, :4] == 0) and sorted(done[:, 4].tolist()) == [0] * 4 + [1] * 4
    assert np.all(np.asarray(data["terminal"]) == 0)
    assert int(state["mpo"]["steps"]) == 2 * 3  # learning from the second iteration on (4 trajectories)

    # seed 2: its own directory, replay and learning curve
    seed2_dir = run_dir.replace("__full__1__", "__full__2__")
    state2, meta2 = _state(seed2_dir)
    assert common.read_run_config(seed2_dir, sx.Args, "sacx_mjx.py").seed == 2
    assert meta2["episodes"] == 4 and [r["env_steps"] for r in meta2["rows"]] == [10, 20, 40]
    assert not np.array_equal(np.asarray(data["action"]), np.asarray(state2["replay"]["data"]["action"]))


def test_resume_equals_uninterrupted_and_seed_one_of_two_equals_its_own_run(full_run, tmp_path, capsys):
    """Seed 1 alone, stopped halfway and resumed, ends exactly where seed 1 alone uninterrupted
    ends; seed 1 of the two-seed process collected the same data and counts (see assert_same_seed)."""
    args, pair_dir = full_run
    alone = sx.train(_tiny(tmp_path, exp_name="alone"))
    # checkpoint_every=0: this first part checkpoints only at its end, which resume starts from
    first = sx.train(_tiny(tmp_path, exp_name="part", total_env_steps=20, checkpoint_every=0))
    capsys.readouterr()
    sx.main(["--resume", first])  # --total-env-steps 20 is the run's: 2 iterations, both done
    assert "K=2 learner steps per seed and iteration, 2 iterations" in capsys.readouterr().err
    assert (
        sx.parse_args(["--resume", first, "--checkpoint-every", "100"]).checkpoint_every == 100
    )  # given, at its default
    resumed = sx.train(sx.parse_args(["--resume", first, "--total-env-steps", "40"]))
    assert resumed == first
    a, meta_a = _state(alone)
    b, meta_b = _state(resumed)
    c, meta_c = _state(pair_dir)
    assert meta_b["iteration"] == 4 and meta_b["episodes"] == meta_a["episodes"] == meta_c["episodes"]
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert_same_seed(a, c, skip_floats_under=("['mpo']",))
    with open(os.path.join(resumed, "learning_curve.csv")) as f:
        assert [int(r["env_steps"]) for r in csv.DictReader(f)] == [10, 20, 40]
    # three runs of one config, a resume among them: the iteration compiled once
    assert common.run.compiled_count(sx.get_learner(dataclasses.replace(args, num_seeds=1))[1].iteration) == 1
    # a damaged checkpoint is refused with one line that says so
    path = max(
        glob.glob(os.path.join(resumed, "checkpoints", "4", "state", "**", "d", "*"), recursive=True),
        key=os.path.getsize,
    )
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    with pytest.raises(SystemExit, match="is damaged") as e:
        sx.main(["--resume", resumed])
    assert "\n" not in str(e.value)


def test_a_signal_stops_with_a_checkpoint_and_a_kill_after_one_leaves_no_hole(tmp_path, monkeypatch, capsys):
    """SIGTERM in iteration 3: the run finishes it, checkpoints, says so in one line and exits with
    143; resumed, it ends bit-exactly where one without a stop does. A copy taken right after the
    checkpoint of iteration 2 (what a kill -9 there leaves), resumed, has curves without a hole."""
    alone = sx.train(_tiny(tmp_path / "alone", exp_name="alone"))
    killed = str(tmp_path / "killed")
    signal_in_iteration_3(monkeypatch, signal.SIGTERM, killed)
    argv = [
        w
        for k, v in dataclasses.asdict(_tiny(tmp_path, exp_name="sig")).items()
        if v != getattr(sx.Args(), k)
        for w in common.flag_text(k, v).split()
    ]
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        sx.main(argv)
    monkeypatch.undo()
    (run,) = glob.glob(os.path.join(tmp_path, "jaco__sig__1__*"))
    err = [line.split("\r")[-1] for line in capsys.readouterr().err.splitlines()]
    assert (
        e.value.code == 143
        and sum(line.startswith("SIGTERM: the run stops after the iteration in flight") for line in err) == 1
    )
    assert (
        err[-1]
        == f"sacx_mjx.py: stopped by SIGTERM at iteration 3, with its checkpoint; continue with: python sacx_mjx.py --resume {run}"
    )
    a, _ = _state(alone)
    every_step = [t for t, v in read_scalars(alone).items() if v["steps"] == [10, 20, 30, 40]]
    assert "perf/env_steps_per_s" in every_step
    for d in (run, killed):
        sx.train(sx.parse_args(["--resume", d]))
        b, meta = _state(d)
        assert meta["iteration"] == 4
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        curves = read_scalars(d)
        assert {t: curves[t]["steps"] for t in every_step} == {t: [10, 20, 30, 40] for t in every_step}, d


def test_flags_a_run_ignores_are_named_and_a_small_replay_still_learns():
    assert sx.ignored(sx.Args(sacq_temperature=2.0, learner_steps=8, samples_per_insert=4.0)) == [
        "--sacq-temperature 2.0 is ignored: --schedule sacu draws intentions uniformly",
        "--samples-per-insert 4.0 is ignored: --learner-steps 8 sets the learner steps",
    ]
    assert sx.ignored(sx.Args(schedule="sacq", sacq_temperature=2.0)) == []
    small = sx.Args(num_envs=2, replay_size=16, batch_size=2, learning_starts=1000)
    assert sx.ignored(small) == [
        "--learning-starts 1000 exceeds --replay-size 16: the learner starts once the replay is full"
    ]
    assert [sx.learns(small, it) for it in range(9)] == [False] * 7 + [True] * 2  # full after 8 collects of 2
    assert [sx.learns(sx.Args(num_envs=2, batch_size=2, learning_starts=4), it) for it in range(3)] == [
        False,
        True,
        True,
    ]


def test_bad_input_is_one_line_before_a_run_dir_is_made(tmp_path):
    for argv, match in [
        (["--checkpoint-every", "-1"], r"--checkpoint-every must be >= 0, got -1"),
        (["--checkpoint-every-s", "-1"], r"--checkpoint-every-s must be >= 0, got -1.0"),
        (["--num-envs", "0"], "--num-envs must be positive, got 0"),
        (["--batch-size", "0"], "--batch-size must be positive, got 0"),
        (["--task", "nonexistent_task"], r"unknown task\(s\) \['nonexistent_task'\] for env 'jaco'"),
        (["--aux", "bogus"], r"unknown task\(s\) \['bogus'\]"),
        (["--env", "foo"], "unknown env 'foo'"),
    ]:
        with pytest.raises(SystemExit, match=match) as e:
            sx.main([*argv, "--run-root", str(tmp_path)])
        assert str(e.value).startswith("sacx_mjx.py: error: ") and "\n" not in str(e.value)
        assert os.listdir(tmp_path) == [], argv


def test_resume_of_a_run_without_a_checkpoint_says_what_happened(tmp_path, monkeypatch):
    monkeypatch.setattr(sx, "get_learner", lambda *a: pytest.fail("built before the resume checks"))
    common.write_run_config(str(tmp_path), sx.Args())  # what a run killed before its first checkpoint has
    with pytest.raises(SystemExit, match="holds no complete checkpoint: the run stopped before it wrote its first one"):
        sx.main(["--resume", str(tmp_path)])
    with pytest.raises(SystemExit, match="pass a run directory that sacx_mjx.py wrote"):
        sx.main(["--resume", str(tmp_path / "elsewhere")])
    with open(tmp_path / "config.json", "w") as f:  # a run of an older version: its config has no stamp
        json.dump({k: v for k, v in dataclasses.asdict(sx.Args()).items() if k != "resume"}, f)
    with pytest.raises(
        SystemExit,
        match="config.json was written by an older version of selmo-mjx, which this one "
        "does not continue: start a new run",
    ) as e:
        sx.main(["--resume", str(tmp_path)])
    assert "\n" not in str(e.value)


def test_bad_seed_counts_refused_before_a_run_dir_is_made(tmp_path):
    for argv, match in [
        (["--num-seeds", "0"], "--num-seeds must be positive"),
        (["--num-seeds", "2", "--track"], "use --num-seeds 1 with --track"),
    ]:
        with pytest.raises(SystemExit, match=match):
            sx.main(["--run-root", str(tmp_path), *argv])
    assert os.listdir(tmp_path) == []
