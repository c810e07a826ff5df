"""common/: bank evaluation (OP3 and a hand-checkable toy env), smoothing, timeline and learning
curve files and plots, videos, atomic writes, the plot CLI.

OP3 jit compiles dominate the runtime (35-90 s each on a busy 2-core CPU), so the OP3 tests share
TWO compiled functions through module fixtures: the chunk-of-2 evaluator (the 3-snapshot bank with
a padded last chunk, every single snapshot alone, a permuted bank) and the single-episode rollout
(masking check + video). Chunked vs. unchunked (snapshot_chunk=None) is checked on the toy env,
whose compiles are cheap; the code path does not depend on the env.
"""

import json
import math
import os

import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

import common
from benchmarks.tb_scalars import read_scalars
import envs

NUM_ROLLOUTS = 4


# -- a toy env with the MjxEnv contract whose returns can be written down by hand ----------------
class ToyEnv:
    """x_0 ~ U(0, 0.4) from the key; x_t = x_{t-1} + action; done once x >= threshold; rewards
    "one" = 1 and "pos" = x at EVERY step, also after done, so only the evaluator's masking hides them."""

    task_names = ("one", "pos")
    episode_length = 5

    def __init__(self, threshold=2.5):
        self.threshold = threshold

    def reset(self, rng):
        x = jax.random.uniform(rng, (), minval=0.0, maxval=0.4)
        return self._state(x)

    def step(self, state, action):
        return self._state(state.pipeline_state + action[0])

    def _state(self, x):
        obs = jnp.stack([x, jnp.ones(())])
        metrics = {"one": jnp.ones(()), "pos": x}
        return State(x, obs, x, (x >= self.threshold).astype(jnp.float32), metrics, {})


def constant_policy(params, obs):
    return params["v"] + 0.0 * obs[:1]


def linear_policy(params, obs):
    return jnp.tanh(params["w"] @ obs + params["b"])


@pytest.fixture(scope="module")
def toy():
    return ToyEnv()


def toy_expected(v, x0, horizon=5, threshold=2.5):
    """Hand computation: returns of (one, pos) and length of one masked toy episode."""
    x, one, pos = x0, 0.0, 0.0
    for t in range(1, horizon + 1):
        x += v
        one, pos = one + 1.0, pos + x
        if x >= threshold:
            return one, pos, t
    return one, pos, horizon


def test_toy_masking_and_keys(toy):
    key = jax.random.PRNGKey(7)
    vs = np.array([1.0, 0.0, 0.5], dtype=np.float32)  # ends at step 3, never, at the last step
    res = common.evaluate_policies(toy, constant_policy, {"v": vs[:, None]}, key, num_rollouts=3)
    for j, v in enumerate(vs):
        for i in range(3):
            x0 = float(toy.reset(jax.random.fold_in(key, i)).pipeline_state)  # the documented key rule
            one, pos, length = toy_expected(float(v), x0)
            assert res["lengths"][j, i] == length
            np.testing.assert_allclose(res["one_returns"][j, i], one, rtol=1e-6)
            np.testing.assert_allclose(res["pos_returns"][j, i], pos, rtol=1e-5)
    np.testing.assert_array_equal(res["lengths"][0], 3)
    np.testing.assert_array_equal(res["lengths"][1:], 5)
    np.testing.assert_allclose(res["pos_mean"], res["pos_returns"].mean(axis=1), rtol=1e-6)
    np.testing.assert_allclose(res["pos_std"], res["pos_returns"].std(axis=1), rtol=1e-5)
    np.testing.assert_allclose(res["length_mean"], [3, 5, 5])
    assert res["one_mean"].shape == res["length_mean"].shape == (3,)
    # The first rollouts do not depend on how many there are; chunking and order do not matter.
    fewer = common.evaluate_policies(toy, constant_policy, {"v": vs[:, None]}, key, num_rollouts=2)
    np.testing.assert_array_equal(fewer["pos_returns"], res["pos_returns"][:, :2])
    chunked = common.evaluate_policies(toy, constant_policy, {"v": vs[::-1, None]}, key, 3, snapshot_chunk=2)
    np.testing.assert_array_equal(chunked["pos_returns"], res["pos_returns"][::-1])


def test_toy_chunked_equals_unchunked(toy):
    key = jax.random.PRNGKey(3)
    bank = {"v": np.linspace(0.0, 1.2, 5, dtype=np.float32)[:, None], "unused": np.zeros((5, 2, 2))}
    whole = common.evaluate_policies(toy, constant_policy, bank, key, num_rollouts=3)
    for chunk in (1, 2, 5, 8):  # exact, padded last chunk, one chunk, one padded chunk larger than the bank
        part = common.evaluate_policies(toy, constant_policy, bank, key, num_rollouts=3, snapshot_chunk=chunk)
        assert part.keys() == whole.keys()
        for k in whole:
            np.testing.assert_array_equal(part[k], whole[k], err_msg=f"{k}, chunk {chunk}")
    with pytest.raises(ValueError, match="snapshot_chunk"):
        common.evaluate_policies(toy, constant_policy, bank, key, snapshot_chunk=0)


def test_toy_done_at_reset_has_length_zero():
    res = common.evaluate_policies(
        ToyEnv(threshold=-1.0), constant_policy, {"v": np.ones((1, 1))}, jax.random.PRNGKey(0), 2
    )
    np.testing.assert_array_equal(res["lengths"], [[0, 0]])
    np.testing.assert_array_equal(res["one_returns"], [[0, 0]])


def test_evaluator_rejects_bad_stacks(toy):
    with pytest.raises(ValueError, match="leading"):
        common.evaluate_policies(
            toy, constant_policy, {"v": np.zeros((2, 1)), "u": np.zeros((3, 1))}, jax.random.PRNGKey(0)
        )
    with pytest.raises(ValueError, match="num_rollouts"):
        common.evaluate_policies(toy, constant_policy, {"v": np.zeros((2, 1))}, jax.random.PRNGKey(0), num_rollouts=0)


# -- OP3 --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def op3():
    # A 3-degree tilt limit makes even a zero-action OP3 terminate within a few steps.
    return envs.make("op3", episode_length=8, max_tilt_deg=3.0)


@pytest.fixture(scope="module")
def bank(op3):
    scales = jnp.array([0.0, 0.1, 1.0])
    w = jax.random.normal(jax.random.PRNGKey(0), (3, op3.action_size, op3.observation_size)) * scales[:, None, None]
    b = jax.random.normal(jax.random.PRNGKey(1), (3, op3.action_size)) * scales[:, None]
    return {"w": w, "b": b}


KEY = jax.random.PRNGKey(2)


@pytest.fixture(scope="module")
def full(op3, bank):
    """The whole bank of 3 in chunks of 2 (the last one padded): the one compiled evaluator."""
    return common.evaluate_policies(op3, linear_policy, bank, KEY, num_rollouts=NUM_ROLLOUTS, snapshot_chunk=2)


def _assert_same(a, b, rows_a=slice(None), rows_b=slice(None)):
    for k in b:
        np.testing.assert_allclose(a[k][rows_a], b[k][rows_b], rtol=1e-5, atol=1e-6, err_msg=k)


def test_op3_result_layout(op3, full):
    for task in op3.task_names:
        assert full[f"{task}_mean"].shape == full[f"{task}_std"].shape == (3,)
        assert full[f"{task}_returns"].shape == (3, NUM_ROLLOUTS)
        assert np.all(np.isfinite(full[f"{task}_returns"])) and np.all(full[f"{task}_returns"] >= 0)
    assert full["lengths"].shape == (3, NUM_ROLLOUTS) and full["lengths"].dtype.kind == "i"
    assert np.all(full["lengths"] >= 1) and np.all(full["lengths"] <= op3.episode_length)
    assert np.any(full["lengths"] < op3.episode_length)  # early termination happens here
    assert len(np.unique(full["lengths"])) > 1


def test_op3_each_snapshot_alone(op3, bank, full):
    for j in range(3):
        alone = common.evaluate_policies(
            op3, linear_policy, jax.tree.map(lambda x: x[j : j + 1], bank), KEY, NUM_ROLLOUTS, snapshot_chunk=2
        )
        _assert_same(alone, full, slice(None), slice(j, j + 1))
    permuted = jax.tree.map(lambda x: x[jnp.array([2, 0, 1])], bank)
    res = common.evaluate_policies(op3, linear_policy, permuted, KEY, NUM_ROLLOUTS, snapshot_chunk=2)
    _assert_same(res, full, slice(None), np.array([2, 0, 1]))


def test_op3_masking_matches_a_recorded_rollout(op3, bank, full):
    """The evaluator's length and returns equal the recorded episode cut at its first done."""
    j, i = 1, 0
    traj = common.rollout(op3, linear_policy, common.take_snapshot(bank, j), jax.random.fold_in(KEY, i))
    assert traj["qpos"].shape == (op3.episode_length + 1, op3.mj_model.nq)
    n = common.episode_end(traj["done"])
    assert n == full["lengths"][j, i] < op3.episode_length
    for task in op3.task_names:
        np.testing.assert_allclose(
            full[f"{task}_returns"][j, i], traj["rewards"][task][1 : n + 1].sum(), rtol=1e-4, atol=1e-6
        )


def test_op3_descriptors_separate_constant_action_policies(op3, bank):
    """Two pairs of snapshots that hold opposite constant joint targets (w = 0, b = +-1.2 s for a
    fixed sign pattern s, each pair's two 0.02 apart) are far apart in behaviour space between the
    pairs and close within them; the chunk-of-2 evaluator of `full` serves them."""
    signs = np.where(np.arange(op3.action_size) % 2, 1.0, -1.0)
    b = np.stack([1.2 * signs, 1.2 * signs + 0.02, -1.2 * signs, -1.2 * signs + 0.02]).astype(np.float32)
    held = {"w": jnp.zeros((4, *bank["w"].shape[1:]), bank["w"].dtype), "b": jnp.asarray(b)}
    res = common.evaluate_policies(op3, linear_policy, held, KEY, NUM_ROLLOUTS, snapshot_chunk=2)
    assert res["behaviour"].shape == (4, 2 * len(op3.behaviour_feature_names)) == (4, 60)
    assert np.all(np.isfinite(res["behaviour"]))
    d = common.behaviour_distances(res["behaviour"])
    within, between = max(d[0, 1], d[2, 3]), d[:2, 2:].min()
    assert between > 4 * within, (within, between)  # 1.96 vs 0.39 when written
    assert sorted(common.farthest_point_sampling(res["behaviour"], 2, exclude=()) // 2) == [0, 1]


@pytest.fixture(scope="module")
def frames(op3, bank, offscreen_gl):
    return common.rollout_frames(
        op3,
        linear_policy,
        common.take_snapshot(bank, 1),
        jax.random.fold_in(KEY, 0),
        height=48,
        width=64,
        until_done=False,
    )


def test_video_decodes_to_frame_count(op3, bank, frames, full, tmp_path):
    assert len(frames) == op3.episode_length + 1
    assert frames[0].shape == (48, 64, 3) and frames[0].dtype == np.uint8
    assert frames[0].std() > 0  # something was drawn
    path = tmp_path / "snap.mp4"
    common.write_video(path, frames, fps=1 / op3.ctrl_dt)
    reader = imageio.get_reader(path)
    decoded = [f for f in reader]
    assert reader.get_meta_data()["fps"] == pytest.approx(20.0)
    reader.close()
    assert len(decoded) == len(frames) and decoded[0].shape == (48, 64, 3)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # no temp files left
    # until_done stops at the terminating step: the first done of the recorded episode.
    short = common.rollout_frames(
        op3, linear_policy, common.take_snapshot(bank, 1), jax.random.fold_in(KEY, 0), height=48, width=64
    )
    assert len(short) == full["lengths"][1, 0] + 1


def test_offscreen_gl_problem_is_one_line_that_says_what_to_install():
    line = common.offscreen_gl_problem("no_such_gl")
    assert line.startswith("offscreen rendering is unavailable: MUJOCO_GL=no_such_gl") and "\n" not in line
    assert "invalid value for environment variable MUJOCO_GL" in line  # the child's own error
    osmesa = common.offscreen_gl_problem("osmesa")  # None where OSMesa is installed (CI)
    assert osmesa is None or ("libOSMesa" in osmesa and "apt-get install libosmesa6" in osmesa and "\n" not in osmesa)


def test_montage_and_gif(tmp_path):
    # Made-up frames: tiling and writing need no renderer, so this runs where OSMesa is missing too.
    frames = [np.random.default_rng(i).integers(0, 256, (48, 64, 3), dtype=np.uint8) for i in range(9)]
    tiles = common.montage([frames, frames[:3]], ["episode 100", "episode 200"])
    assert len(tiles) == len(frames) and tiles[0].shape == (48, 128, 3)
    np.testing.assert_array_equal(tiles[-1][30:, 64:], frames[2][30:])  # the short one holds its last frame
    assert not np.array_equal(tiles[0][:8, :64], frames[0][:8])  # the label strip was drawn
    grid = common.montage([frames[:2]] * 3, ncols=2)
    assert grid[0].shape == (96, 128, 3) and not grid[0][48:, 64:].any()
    odd = [np.full((7, 9, 3), 100, np.uint8)] * 3  # odd sizes are padded for H.264
    common.write_video(tmp_path / "odd.mp4", odd)
    assert imageio.get_reader(tmp_path / "odd.mp4").count_frames() == 3
    common.write_video(tmp_path / "m.gif", tiles[:4], fps=10)
    assert len(imageio.mimread(tmp_path / "m.gif")) == 4


# -- smoothing ---------------------------------------------------------------------------------
def test_exponential_smooth_hand_computation():
    y = np.array([1.0, 0.0, 0.0, 4.0])
    a = math.exp(-1.0 / 1.5)
    # s_0 = (1 + 0 a + 0 a^2 + 4 a^3) / (1 + a + a^2 + a^3), s_1 = (a + 0 + 0 + 4 a^2) / (a + 1 + a + a^2)
    expected0 = (1 + 4 * a**3) / (1 + a + a**2 + a**3)
    expected1 = (a + 4 * a**2) / (1 + 2 * a + a**2)
    s = common.exponential_smooth(y, 1.5)
    np.testing.assert_allclose(s[:2], [expected0, expected1], rtol=1e-12)
    weights = np.exp(-np.abs(np.subtract.outer(np.arange(4), np.arange(4))) / 1.5)
    np.testing.assert_allclose(s, weights @ y / weights.sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(common.exponential_smooth(np.full(50, 3.0)), 3.0, rtol=1e-12)  # edges unbiased
    np.testing.assert_array_equal(common.exponential_smooth(y, 0), y)
    # NaNs get weight 0 and are filled from their neighbours.
    s_nan = common.exponential_smooth([1.0, np.nan, 3.0], 1.0)
    b = math.exp(-1.0)
    np.testing.assert_allclose(s_nan, [(1 + 3 * b**2) / (1 + b**2), 2.0, (3 + b**2) / (1 + b**2)], rtol=1e-12)
    assert np.isnan(common.exponential_smooth([np.nan, np.nan])).all()


# -- timeline files and plot -------------------------------------------------------------------
def _png_size(path):
    with open(path, "rb") as f:
        header = f.read(24)
    assert header[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(header[16:20], "big"), int.from_bytes(header[20:24], "big")


def test_timeline_csv_and_png(full, tmp_path):
    episodes = np.array([100, 200, 300])
    common.write_timeline_csv(tmp_path / common.TIMELINE_CSV, episodes, full)
    header = (tmp_path / common.TIMELINE_CSV).read_text().splitlines()[0].split(",")
    assert header == [
        "episodes",
        "walk_forward_mean",
        "walk_forward_std",
        "walk_backward_mean",
        "walk_backward_std",
        "length_mean",
    ]
    ep, back = common.read_timeline_csv(tmp_path / common.TIMELINE_CSV)
    np.testing.assert_array_equal(ep, episodes)
    for k, v in back.items():
        np.testing.assert_allclose(v, full[k], rtol=1e-7)
    png = tmp_path / common.TIMELINE_PNG
    common.plot_timeline(png, episodes, full, ["walk_forward", "walk_backward"], "OP3 test")
    assert _png_size(png) == common.timeline_png_size(2) == (800, 320)
    # From the CSV via the CLI, 4 synthetic tasks: two rows of panels.
    many = {f"t{k}_{s}": np.random.default_rng(k).random(30) for k in range(4) for s in ("mean", "std")}
    common.write_timeline_csv(tmp_path / "many.csv", np.arange(30) * 100, many)
    common.main(["plot-timeline", str(tmp_path / "many.csv"), "--out", str(tmp_path / "many.png")])
    assert _png_size(tmp_path / "many.png") == common.timeline_png_size(4) == (1200, 640)
    with pytest.raises(ValueError, match="entries"):
        common.write_timeline_csv(tmp_path / "bad.csv", [1, 2], full)


def test_select_snapshots():
    episodes = [100, 200, 300]
    results = {"walk_forward_mean": np.array([0.1, 0.9, 0.3]), "walk_backward_mean": np.array([0.5, 0.0, 0.2])}
    picks = common.select_snapshots(episodes, results, at_episodes=[0, 260], best_on=["walk_forward", "walk_backward"])
    assert picks == [(0, "episode 100"), (2, "episode 300"), (1, "best walk_forward: episode 200")]
    with pytest.raises(ValueError, match="lift_red_mean"):
        common.select_snapshots(episodes, results, best_on=["lift_red"])


# -- learning curves ---------------------------------------------------------------------------
def test_learning_curves(tmp_path):
    rows_a = [
        dict(env_steps=s, episodes=s // 10, eval_return_mean=m, eval_return_std=0.5, wall_time=s / 100)
        for s, m in [(0, 0.0), (100, 1.0), (200, 2.0)]
    ]
    rows_b = [(0, 0, 2.0, 0.1, 0.0), (100, 10, 3.0, 0.1, 1.0), (200, 20, 4.0, 0.1, 2.0)]
    (tmp_path / "a").mkdir()
    common.write_learning_curve_csv(tmp_path / "a" / common.LEARNING_CURVE_CSV, rows_a)
    common.write_learning_curve_csv(tmp_path / "b.csv", rows_b)
    assert (tmp_path / "b.csv").read_text().splitlines()[0] == ",".join(common.LEARNING_CURVE_COLUMNS)
    np.testing.assert_array_equal(common.read_learning_curve_csv(tmp_path / "a")["eval_return_mean"], [0, 1, 2])
    # A third run on another x grid, covering only 50..150.
    common.write_learning_curve_csv(tmp_path / "c.csv", [(50, 5, 10.0, 0, 0), (150, 15, 20.0, 0, 1)])

    out = tmp_path / "fig5.png"
    agg = common.plot_learning_curves(
        out,
        {"early": [tmp_path / "a", tmp_path / "b.csv"], "none": [tmp_path / "b.csv"]},
        sigma=0,
        table_path=tmp_path / "fig5.csv",
    )
    assert _png_size(out) == (700, 450)
    np.testing.assert_allclose(agg["early"]["x"], [0, 100, 200])
    np.testing.assert_allclose(agg["early"]["mean"], [1, 2, 3])
    np.testing.assert_allclose(agg["early"]["std"], [1, 1, 1])
    np.testing.assert_allclose(agg["none"]["std"], 0.1)  # one seed: the band is its eval std
    assert str(agg["none"]["band"]) == "std over eval episodes"
    assert len((tmp_path / "fig5.csv").read_text().splitlines()) == 1 + 6
    smoothed = common.aggregate_runs([common.read_learning_curve_csv(tmp_path / "b.csv")])
    np.testing.assert_allclose(smoothed["mean"], common.exponential_smooth([2.0, 3.0, 4.0], 1.5))
    mixed = common.aggregate_runs(
        [common.read_learning_curve_csv(p) for p in (tmp_path / "b.csv", tmp_path / "c.csv")], sigma=0
    )
    assert mixed["x"][0] == 50 and mixed["x"][-1] == 150 and len(mixed["x"]) == 200
    np.testing.assert_allclose(mixed["raw_mean"][[0, -1]], [(2.5 + 10) / 2, (3.5 + 20) / 2])

    common.main(
        [
            "plot-curves",
            "--out",
            str(tmp_path / "cli.png"),
            "--x",
            "episodes",
            f"early={tmp_path / 'a'},{tmp_path / 'b.csv'}",
            f"sacx={tmp_path / 'c.csv'}",
        ]
    )
    assert _png_size(tmp_path / "cli.png") == (700, 450)
    assert (tmp_path / "cli.csv").exists()
    with pytest.raises(ValueError, match="LABEL=RUN"):
        common.parse_run_groups(["nolabel"])
    with pytest.raises(ValueError, match="keys"):
        common.write_learning_curve_csv(tmp_path / "x.csv", [{"env_steps": 1}])


# -- atomic writes -----------------------------------------------------------------------------
def test_atomic_writes(tmp_path):
    path = tmp_path / "sub" / "bank.bin"
    common.atomic_write_bytes(path, b"old")
    assert path.read_bytes() == b"old" and oct(path.stat().st_mode & 0o777) == "0o644"
    with pytest.raises(RuntimeError):
        with common.atomic_replace(path) as tmp:
            assert tmp.endswith(".bin") and os.path.dirname(tmp) == str(path.parent)
            with open(tmp, "wb") as f:
                f.write(b"half")
            raise RuntimeError("crash mid-write")
    assert path.read_bytes() == b"old"
    assert os.listdir(path.parent) == ["bank.bin"]  # the temporary file is gone
    with common.atomic_replace(tmp_path / "arr.npy") as tmp:
        np.save(tmp, np.arange(3))
    np.testing.assert_array_equal(np.load(tmp_path / "arr.npy"), np.arange(3))
    common.atomic_write_text(path, "new")
    assert path.read_text() == "new"


# -- command-line runs -------------------------------------------------------------------------
def test_track_without_wandb_is_refused_in_one_line_before_a_run_dir_is_made(tmp_path, monkeypatch):
    import sys

    import rhpo_mjx
    import sacx_mjx
    import selmo_mjx

    monkeypatch.setitem(sys.modules, "wandb", None)  # as if not installed: import raises
    for main, argv in [(selmo_mjx.main, []), (rhpo_mjx.main, ["--phase", "none"]), (sacx_mjx.main, [])]:
        with pytest.raises(SystemExit, match=r'--track needs the wandb package: pip install -e "\.\[track\]"') as e:
            main(["--track", "--run-root", str(tmp_path), *argv])
        assert "\n" not in str(e.value)
    assert os.listdir(tmp_path) == []


def test_checkpoint_due_by_iterations_or_wall_time():
    assert common.checkpoint_due(50, 50, 1.0, 600.0) and not common.checkpoint_due(49, 50, 1.0, 600.0)
    assert common.checkpoint_due(49, 50, 600.0, 600.0)  # wall time alone
    assert not common.checkpoint_due(49, 50, 10_000.0, 0.0)  # 0 turns the clock off ...
    assert not common.checkpoint_due(7, 0, 1.0, 600.0) and common.checkpoint_due(
        7, 0, 601.0, 600.0
    )  # ... and iterations


def test_file_digests_find_a_truncated_changed_or_missing_file(tmp_path):
    folder = tmp_path / "ckpt"
    (folder / "state" / "d").mkdir(parents=True)
    (folder / "state" / "d" / "a").write_bytes(b"x" * 1000)
    (folder / "meta").write_text("{}")
    assert common.file_digest_problem(folder) == "files.sha256.json missing"
    common.write_file_digests(folder)
    assert common.file_digest_problem(folder) is None
    os.truncate(folder / "state" / "d" / "a", 500)
    assert common.file_digest_problem(folder) == os.path.join("state", "d", "a") + " has 500 of its 1000 bytes"
    (folder / "state" / "d" / "a").write_bytes(b"y" * 1000)
    assert common.file_digest_problem(folder).endswith("fails its checksum")
    os.remove(folder / "meta")
    common.write_file_digests(folder)
    (folder / "state" / "d" / "a").unlink()
    assert common.file_digest_problem(folder) == os.path.join("state", "d", "a") + " missing"


def test_checkpoint_round_trip_from_shapes_and_what_it_refuses(tmp_path):
    """One format for all three scripts: any pytree (zero-size leaves too) restored into a template
    of arrays or of shapes; one line for a missing, older, damaged or other-config checkpoint."""
    run = str(tmp_path / "run")
    state = {"a": jnp.arange(3.0), "empty": jnp.zeros((0, 2)), "n": jnp.ones((2,), jnp.int32)}
    common.save_checkpoint(run, 5, state, {"iteration": 5})
    got, meta = common.restore_checkpoint(run, jax.eval_shape(lambda: state), "x_mjx.py")
    assert meta == {"iteration": 5} and got["empty"].shape == (0, 2)
    for k in state:
        np.testing.assert_array_equal(got[k], state[k])
    assert common.latest_checkpoint(run, "x_mjx.py") == 5
    with pytest.raises(common.CheckpointError, match="does not match this config|from another config"):
        common.restore_checkpoint(run, {**state, "a": jnp.zeros(4)}, "x_mjx.py")
    # a checkpoint without its file digests is refused before orbax reads it
    folder = os.path.join(run, "checkpoints", "5")
    os.remove(os.path.join(folder, common.FILE_DIGESTS))
    with pytest.raises(common.CheckpointError, match=r"checkpoints/5 is damaged \(files.sha256.json missing\)") as e:
        common.restore_checkpoint(run, state, "x_mjx.py")
    assert "\n" not in str(e.value)
    # one of an older version, without leaf checksums: one line that says so
    with open(os.path.join(folder, "meta", "metadata")) as f:
        old = {k: v for k, v in json.load(f).items() if k != "checksums"}
    with open(os.path.join(folder, "meta", "metadata"), "w") as f:
        json.dump(old, f)
    with pytest.raises(common.CheckpointError, match="was written by an older version of selmo-mjx .*start a new run"):
        common.restore_checkpoint(run, state, "x_mjx.py", step=5)
    # values that orbax reads back without complaint but that differ from what was saved (here the
    # recorded checksums are off instead; `step` given, so the file digests are not checked): the
    # leaf checksums catch it
    common.save_checkpoint(run, 6, state, {"iteration": 6})
    folder = os.path.join(run, "checkpoints", "6")
    with open(os.path.join(folder, "meta", "metadata")) as f:
        meta6 = json.load(f)
    with open(os.path.join(folder, "meta", "metadata"), "w") as f:
        json.dump({**meta6, "checksums": [c + 1 for c in meta6["checksums"]]}, f)
    with pytest.raises(common.CheckpointError, match="checksum mismatch"):
        common.restore_checkpoint(run, state, "x_mjx.py", step=6)


def test_quiet_third_party_moves_warnings_to_a_file_and_keeps_errors(tmp_path):
    import logging

    seen = []
    handler = logging.Handler()
    handler.emit = lambda record: seen.append(record.getMessage())
    absl = logging.getLogger("absl")
    absl.addHandler(handler)
    try:
        undo = common.quiet_third_party(str(tmp_path / "third_party.log"))
        absl.warning("Removing existing directory since it is not finalized.")
        absl.error("a real error")
        undo()
        absl.warning("after")
    finally:
        absl.removeHandler(handler)
    assert seen == ["a real error", "after"]
    assert (
        tmp_path / "third_party.log"
    ).read_text() == "WARNING absl Removing existing directory since it is not finalized.\n"


def test_keep_redrawing_refreshes_until_stopped():
    import time

    class Bar:
        refreshes = 0

        def refresh(self):
            self.refreshes += 1

    bar = Bar()
    stop = common.keep_redrawing(bar, every_s=0.01)
    time.sleep(0.2)
    stop()
    count = bar.refreshes
    time.sleep(0.05)
    assert count >= 3 and bar.refreshes == count


def test_importing_the_scripts_prints_nothing():
    """MJX's 'Failed to import warp' lines (its optional GPU backend) stay off a user's terminal."""
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run(
        [sys.executable, "-c", "import selmo_mjx, rhpo_mjx, sacx_mjx"],
        cwd=repo,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout == "" and "warp" not in r.stderr, (r.stdout, r.stderr[-2000:])


# -- run configs, resume flags, run folders ------------------------------------------------------
def test_run_config_is_checked_and_each_refusal_names_its_file(tmp_path):
    import sacx_mjx

    run = tmp_path / "run"
    run.mkdir()
    common.write_run_config(str(run), sacx_mjx.Args(aux=("reach_red",), checkpoint_every_s=60, resume="elsewhere"))
    args = common.read_run_config(str(run), sacx_mjx.Args, "sacx_mjx.py")  # JSON lists back to tuples, no resume
    assert args == sacx_mjx.Args(aux=("reach_red",), checkpoint_every_s=60.0)
    path = run / "config.json"
    config = json.loads(path.read_text())
    for text, message in [
        ("[]", f"{path} is damaged (a JSON list, not the run's flags); restore it from a copy"),
        (json.dumps(config)[:50], f"{path} is damaged (JSONDecodeError: "),
        (
            json.dumps({**config, "num_envs": "four"}),
            f"{path} is damaged: num_envs is 'four', not of type int; correct it",
        ),
        (json.dumps({**config, "aux": [1]}), f"{path} is damaged: aux is [1], not of type tuple[str, ...]"),
        (json.dumps({**config, "schedule": "sacz"}), f"{path} is damaged: schedule is 'sacz', not of type Literal"),
        (json.dumps({**config, "episode_length": True}), f"{path} is damaged: episode_length is True, not of type int"),
        (
            json.dumps({**config, "env_config": [], "eta_r": 1}),
            f"{path} is damaged: it sets env_config, eta_r, which sacx_mjx.py does not know; correct it",
        ),
        (json.dumps({k: v for k, v in config.items() if k != "aux"}), f"{path} is damaged: it lacks aux; correct it"),
        (
            json.dumps({k: v for k, v in config.items() if k != "config_version"}),
            f"{path} was written by an older version of selmo-mjx, which this one does not continue: start a new run",
        ),
    ]:
        path.write_text(text)
        with pytest.raises(ValueError) as e:
            common.read_run_config(str(run), sacx_mjx.Args, "sacx_mjx.py")
        assert str(e.value).startswith(message) and "\n" not in str(e.value), str(e.value)
    path.write_text(json.dumps(config))
    with pytest.raises(ValueError, match=f"^{path} was written by sacx_mjx.py, not rhpo_mjx.py: use sacx_mjx.py$"):
        common.read_run_config(str(run), sacx_mjx.Args, "rhpo_mjx.py")
    with pytest.raises(
        ValueError, match=f"^{tmp_path} has no config.json: pass a run directory that sacx_mjx.py wrote"
    ):
        common.read_run_config(str(tmp_path), sacx_mjx.Args, "sacx_mjx.py")


def test_a_run_root_that_cannot_hold_runs_is_one_line_from_every_script(tmp_path):
    import rhpo_mjx
    import sacx_mjx
    import selmo_mjx

    for main, argv in [(selmo_mjx.main, []), (rhpo_mjx.main, ["--phase", "none"]), (sacx_mjx.main, [])]:
        with pytest.raises(SystemExit) as e:
            main(["--run-root", "/dev/null/runs", *argv])
        assert str(e.value).endswith(
            "error: --run-root /dev/null/runs cannot hold run directories: /dev/null is not a "
            "folder; pass a folder (one that does not exist yet is made)"
        ), str(e.value)
    common.check_run_root(str(tmp_path / "not" / "yet"))  # made when the run starts
    assert os.listdir(tmp_path) == []


def test_run_command_ends_each_failure_in_one_line():
    import errno

    def fails(e):
        def run():
            raise e

        return run

    for e, code in [
        (ValueError("--num-envs must be positive"), "x.py: error: --num-envs must be positive"),
        (
            OSError(errno.ENOSPC, "No space left on device", "runs/r/bank/chunk_1"),
            "x.py: error: No space left on device (runs/r/bank/chunk_1): free space on that disk; a run with a "
            "checkpoint continues from its last one with --resume RUN (the checkpoints written so far are intact)",
        ),
        (common.Stopped(15, 7, "python x.py --resume runs/r"), 143),
    ]:
        with pytest.raises(SystemExit) as exit_:
            common.run_command("x.py", fails(e))
        assert exit_.value.code == code
    assert str(common.Stopped(2, 7, "python x.py --resume runs/r")) == (
        "stopped by SIGINT at iteration 7, with its checkpoint; continue with: python x.py --resume runs/r"
    )
    assert common.run_command("x.py", lambda: "runs/r") == "runs/r"


def test_a_full_disk_refuses_the_checkpoint_before_orbax_writes(tmp_path, monkeypatch):
    import errno
    import shutil
    import types

    state = {"a": jnp.arange(1000.0)}
    monkeypatch.setattr(shutil, "disk_usage", lambda path: types.SimpleNamespace(total=8000, used=6000, free=2000))
    with pytest.raises(OSError) as e:
        common.save_checkpoint(str(tmp_path / "run"), 3, state, {})
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(tmp_path / "run" / "checkpoints" / "3")
    assert e.value.strerror == "No space left on device for a checkpoint of 3.9 KB (2.0 KB free)"
    assert os.listdir(tmp_path / "run") == []


def test_a_checkpoint_of_a_step_already_written_is_skipped(tmp_path):
    # A stop signal during a periodic checkpoint ends the loop at that step, whose end-of-run
    # checkpoint orbax would refuse ("Checkpoint for step 25 already exists").
    run_dir, args = str(tmp_path / "run"), common.RunArgs()
    with common.session([args], [run_dir], "x_mjx.py", resuming=False, progress=False) as run:
        run.checkpoint(25, [({"a": jnp.arange(3.0)}, {"iteration": 25})])
        run.checkpoint(25, [({"a": jnp.zeros(3)}, {"iteration": 25})])  # no error, nothing rewritten
        run.checkpoint(26, [({"a": jnp.ones(3)}, {"iteration": 26})])
    got, meta = common.restore_checkpoint(run_dir, {"a": jnp.zeros(3)}, "x_mjx.py", step=25)
    np.testing.assert_array_equal(got["a"], np.arange(3.0))
    assert common.latest_checkpoint(run_dir, "x_mjx.py") == 26


def test_flush_writer_puts_everything_on_disk_and_writers_never_share_a_file(tmp_path):
    writer = common.summary_writer(str(tmp_path))
    for step in range(1, 40):
        writer.add_scalar("x", float(step), step)
    writer = common.flush_writer(writer)  # what a kill now would leave on disk:
    assert read_scalars(tmp_path)["x"]["steps"] == list(range(1, 40))
    writer.add_scalar("x", 40.0, 40)
    other = common.summary_writer(str(tmp_path))  # a resume in the same second
    other.add_scalar("x", 41.0, 41)
    writer.close()
    other.close()
    assert len(os.listdir(tmp_path)) == 3 and read_scalars(tmp_path)["x"]["steps"] == list(range(1, 42))
    # a kill can cut the last record of an event file short; it is skipped, as TensorBoard does
    last = max((tmp_path / f for f in os.listdir(tmp_path)), key=os.path.getmtime)
    os.truncate(last, os.path.getsize(last) - 3)
    assert read_scalars(tmp_path)["x"]["steps"][-1] in (40, 41)


def test_start_wandb_resumes_the_same_wandb_run(monkeypatch):
    import sys
    import types

    calls = []
    fake = types.SimpleNamespace(init=lambda **kw: calls.append(kw), finish=lambda: calls.append("finish"))
    monkeypatch.setitem(sys.modules, "wandb", fake)
    args = types.SimpleNamespace(wandb_project_name="p", wandb_entity=None)
    common.start_wandb(args, "runs/op3__selmo__1__17/", {"seed": 1})()
    assert calls[0]["id"] == calls[0]["name"] == "op3__selmo__1__17" and calls[0]["resume"] == "allow"
    assert calls[0]["sync_tensorboard"] and calls[1] == "finish"


def test_stop_on_signals_says_so_at_once_and_a_second_ctrl_c_exits_now():
    """In a child process: the first SIGINT prints its line and only asks the run to stop; the
    second one ends the process at once with exit status 130."""
    import signal
    import subprocess
    import sys
    import time

    code = (
        "import sys, time, common\n"
        "received, undo = common.stop_on_signals(lambda name: f'{name}: stopping')\n"
        "print('ready', flush=True)\n"
        "while not received(): time.sleep(0.01)\n"
        "print('asked', received(), flush=True)\n"
        "time.sleep(60)\n"
    )
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    child = subprocess.Popen(
        [sys.executable, "-c", code], cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert child.stdout.readline() == "ready\n"
    child.send_signal(signal.SIGINT)
    assert child.stdout.readline() == f"asked {int(signal.SIGINT)}\n"
    t0 = time.time()
    child.send_signal(signal.SIGINT)
    assert child.wait(timeout=30) == 130 and time.time() - t0 < 10
    assert child.stderr.read().splitlines() == ["SIGINT: stopping", "SIGINT again: exiting now, without a checkpoint"]

    received, undo = common.stop_on_signals(lambda name: f"{name}: stopping")  # in this process
    before = signal.getsignal(signal.SIGTERM)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(0.2)
    undo()
    assert received() == signal.SIGTERM and signal.getsignal(signal.SIGTERM) is not before


def _child(code: str, *signals_after_ready: int):
    """(exit status, stderr lines) of `code` run with `import common` in a child process from the
    repository root; each of `signals_after_ready` is sent once the child prints 'ready'."""
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    child = subprocess.Popen(
        [sys.executable, "-c", "import os, sys, time, common\n" + code],
        cwd=repo,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    if signals_after_ready:
        assert child.stdout.readline() == "ready\n"
        for signum in signals_after_ready:
            child.send_signal(signum)
    status = child.wait(timeout=120)
    return status, child.stderr.read().splitlines()


def test_a_signal_or_failure_before_training_removes_the_new_run_directory(tmp_path):
    # Before the session starts, a run directory holds only its config: it cannot be resumed, so a
    # SIGTERM, a Ctrl-C or an error then takes it away again, with one line.
    import signal

    start = (
        "import dataclasses\n"
        f"args = dataclasses.replace(common.RunArgs(), run_root={str(tmp_path)!r})\n"
        "args.env, args.exp_name = 'op3', 'x'\n"
        "def run():\n"
        "    d = common.new_run_dirs(args, [args])[0]\n"
        "    print('ready', flush=True)\n"
    )
    for signum, name in ((signal.SIGTERM, "SIGTERM"), (signal.SIGINT, "Ctrl-C")):
        status, err = _child(start + "    time.sleep(60)\ncommon.run_command('x.py', run)\n", signum)
        assert status == 128 + signum and len(err) == 1, (status, err)
        assert err[0].startswith(f"x.py: interrupted ({name}); {tmp_path}/op3__x__") and err[0].endswith(
            "removed (it had not started)"
        ), err
        assert os.listdir(tmp_path) == []
    status, err = _child(start + "    raise ValueError('bad input')\ncommon.run_command('x.py', run)\n")
    assert status == 1 and err == ["x.py: error: bad input"] and os.listdir(tmp_path) == []
    # once its session has started, the directory stays
    status, err = _child(
        start + "    with common.session([args], [d], 'x.py', resuming=False, progress=False):\n"
        "        raise ValueError('bad input')\ncommon.run_command('x.py', run)\n"
    )
    assert status == 1 and err == ["x.py: error: bad input"] and len(os.listdir(tmp_path)) == 1


def test_a_run_directory_that_cannot_be_made_names_the_run_root(tmp_path, monkeypatch):
    import dataclasses
    import errno

    def refuse(path, *a, **kw):  # as /proc refuses root, whom os.access lets through
        raise OSError(errno.ENOENT, "No such file or directory", path)

    args = dataclasses.replace(common.RunArgs(), run_root=str(tmp_path))
    args.env, args.exp_name = "op3", "x"
    monkeypatch.setattr(os, "makedirs", refuse)
    with pytest.raises(ValueError, match=rf"^--run-root {tmp_path} cannot hold run directories \(No such file or "):
        common.new_run_dirs(args, [args])
    assert common.MADE_RUN_DIRS == []


def test_a_disk_that_fills_while_a_checkpoint_is_written_is_one_line(tmp_path):
    # The writers' flush fails first (a full disk): its error, with the run directory, is the one line;
    # closing the writers on the way out and tensorboardX's exit hook print nothing more.
    status, err = _child(
        "import errno, jax.numpy as jnp\n"
        "from tensorboardX.event_file_writer import EventFileWriter\n"
        f"run_dir = {str(tmp_path / 'run')!r}\n"
        "def run():\n"
        "    with common.session([common.RunArgs()], [run_dir], 'x.py', resuming=False, progress=False) as r:\n"
        "        r.writers[0].add_scalar('x', 1.0, 1)\n"
        "        def full(self):\n"
        "            raise OSError(errno.ENOSPC, 'No space left on device')\n"
        "        EventFileWriter.flush = full\n"
        "        r.checkpoint(1, [({'a': jnp.arange(3.0)}, {})])\n"
        "common.run_command('x.py', run)\n"
    )
    assert status == 1 and err == [
        f"x.py: error: No space left on device ({tmp_path}/run): free space on that disk; a run with a checkpoint "
        "continues from its last one with --resume RUN (the checkpoints written so far are intact)"
    ], err
    assert not os.path.exists(tmp_path / "run" / "checkpoints")


def test_help_answers_before_jax_loads():
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for script in ("selmo_mjx.py", "rhpo_mjx.py", "sacx_mjx.py"):
        code = (
            f"import runpy, sys\nsys.argv = [{script!r}, '--help']\n"
            f"try:\n    runpy.run_path({script!r}, run_name='__main__')\nexcept SystemExit as e:\n"
            f"    print('exit', e.code, 'jax' in sys.modules, file=sys.stderr)\n"
        )
        r = subprocess.run([sys.executable, "-c", code], cwd=repo, capture_output=True, text=True, timeout=120)
        assert r.stderr.strip().splitlines()[-1] == "exit 0 False", (script, r.stderr[-2000:])
        assert "--resume" in r.stdout and "--total-" in r.stdout
