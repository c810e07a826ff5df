"""Videos of snapshots: one episode of a snapshot's policy mean rendered by MuJoCo, as mp4 or GIF.

    write_snapshot_videos(run_dir, env, bank, results, policy_fn)   run_dir/videos: the chosen
        snapshots (`select_snapshots`: by episode, or the best on a task) and a labelled montage
    evaluate_and_film(run_dir, env, bank, policy_fn, key, args, title)   `evaluate_bank`, then those videos
    rollout_frames(env, policy_fn, params, key) -> frames    `common.evaluate.rollout`, rendered
    write_video(path, frames) / montage(frame_lists, labels)

Rendering needs offscreen GL (MUJOCO_GL=egl or osmesa on a headless machine): the scripts call
`require_offscreen_gl` and `require_video_writer` before training, so that a missing library is
one line at the start, not a failure at the end of a run.
"""

from __future__ import annotations

import functools
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from common._lazy import jax
from common.bank import Bank
from common.evaluate import episode_end, evaluate_bank, rollout, take_snapshot
from common.io import atomic_replace


# What each MUJOCO_GL backend loads, and how a user gets it (the library is what a fresh machine lacks).
_GL_NEEDS = {
    "osmesa": "libOSMesa (Debian/Ubuntu: apt-get install libosmesa6)",
    "egl": "libEGL and a GL driver (Debian/Ubuntu: apt-get install libegl1; NVIDIA: the driver's libEGL_nvidia)",
    "glfw": "a display and libglfw (on a headless machine set MUJOCO_GL=osmesa or MUJOCO_GL=egl)",
}


@functools.lru_cache(maxsize=None)
def offscreen_gl_problem(backend: str | None = None) -> str | None:
    """None if MuJoCo can open a GL context with `backend` (default: $MUJOCO_GL, else glfw), else
    one line naming the missing library and how to install it.

    The context is made in a child process: a missing library fails there without the noise of a
    half-built context's destructor, and a broken driver cannot take this process down with it.
    """
    backend = (backend or os.environ.get("MUJOCO_GL") or "glfw").lower()
    code = (
        "import os, sys\ntry:\n    import mujoco; c = mujoco.GLContext(8, 8); c.make_current(); c.free()\n"
        "except Exception as e:\n    print(f'{type(e).__name__}: {e}', flush=True); os._exit(1)"
    )
    env = {**os.environ, "MUJOCO_GL": backend}
    try:
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        r = None
    if r is not None and r.returncode == 0:
        return None
    lines = [] if r is None else [ln.strip() for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    # "NullFunctionError: Attempt to call an undefined function OSMesaCreateContextExt: the library ..."
    why = (
        ": ".join(lines[0].split(": ")[:2])[:160]
        if lines
        else ("timed out after 120 s" if r is None else f"exit status {r.returncode}")
    )
    needs = _GL_NEEDS.get(backend, f"a GL library for MUJOCO_GL={backend}")
    return f"offscreen rendering is unavailable: MUJOCO_GL={backend} needs {needs} ({why})"


def require_offscreen_gl() -> None:
    """Fail before training, not after it, when the renderer that --capture-video needs is missing."""
    problem = offscreen_gl_problem()
    if problem:
        raise ValueError(f"--capture-video: {problem}")


def _default_camera(env) -> str | int:
    """The model's first named camera (OP3: "track", which follows the robot), else the free one."""
    model = env.mj_model
    for i in range(model.ncam):
        name = model.camera(i).name
        if name:
            return name
    return -1


def rollout_frames(
    env,
    policy_fn,
    params,
    key: jax.Array,
    camera: str | int | None = None,
    height: int = 240,
    width: int = 320,
    until_done: bool = True,
) -> list[np.ndarray]:
    """RGB frames (H, W, 3) uint8 of one episode of the policy mean of one (unstacked) snapshot.

    Frame 0 is `env.reset(key)`, then one frame per control step, up to and including the step
    that ended the episode (`until_done`; else all `env.episode_length` steps). `camera` None picks
    the model's first named camera, else the free camera. Rendering goes through `env.render`
    (MuJoCo's renderer: set MUJOCO_GL=egl or osmesa on a headless machine).
    """
    traj = rollout(env, policy_fn, params, key)
    n = episode_end(traj["done"]) + 1 if until_done else len(traj["done"])
    template = traj["initial_data"]
    states = [template.replace(qpos=traj["qpos"][t], qvel=traj["qvel"][t]) for t in range(n)]
    camera = _default_camera(env) if camera is None else camera
    return env.render(states, height=height, width=width, camera=camera)


def _even(frame: np.ndarray) -> np.ndarray:
    """Edge-pads a frame to even height and width (H.264 with yuv420p needs them)."""
    h, w = frame.shape[:2]
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge") if (h % 2 or w % 2) else frame


def write_video(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float = 20.0) -> None:
    """Writes RGB uint8 frames as an H.264 mp4 (imageio's ffmpeg plugin), or a GIF if path ends in .gif.

    fps 20 = 1 / ctrl_dt of both envs (0.05 s), i.e. real time; pass `1 / env.ctrl_dt` to be
    explicit. Odd frame sizes are edge-padded to even ones (never rescaled). Atomic.
    """
    import imageio.v2 as imageio

    # imageio-ffmpeg starts ffmpeg in its own process group through a Python preexec_fn, which makes
    # the child run Python code between fork and exec: JAX then warns that fork() may deadlock.
    # Without it ffmpeg shares the process group, so a Ctrl-C reaches it too, as it does this process.
    os.environ.setdefault("IMAGEIO_FFMPEG_NO_PREVENT_SIGINT", "1")
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not frames:
        raise ValueError("no frames to write")
    if any(f.shape != frames[0].shape or f.ndim != 3 or f.shape[2] != 3 for f in frames):
        raise ValueError("frames must all be (H, W, 3) of one size")
    path = Path(path)
    with atomic_replace(path) as tmp:
        if path.suffix.lower() == ".gif":
            imageio.mimwrite(tmp, frames, format="GIF", duration=1000.0 / fps, loop=0)
        else:
            writer = imageio.get_writer(
                tmp,
                format="FFMPEG",
                mode="I",
                fps=fps,
                codec="libx264",
                pixelformat="yuv420p",
                macro_block_size=1,
                ffmpeg_log_level="error",
            )
            try:
                for f in frames:
                    writer.append_data(_even(f))
            finally:
                writer.close()


def require_video_writer() -> None:
    """Fail before training, not after it, when the mp4 writer that --capture-video needs is missing."""
    try:
        import imageio_ffmpeg  # noqa: F401  (imageio's FFMPEG plugin)
    except ImportError:
        raise ValueError(
            "--capture-video needs the imageio-ffmpeg package: pip install imageio-ffmpeg "
            "(a dependency in pyproject.toml), or leave --capture-video off"
        ) from None


def montage(
    frame_lists: Sequence[Sequence[np.ndarray]],
    labels: Sequence[str] | None = None,
    ncols: int | None = None,
) -> list[np.ndarray]:
    """Tiles several videos (e.g. snapshots) side by side into one, each tile labelled on top.

    All frames must have one size. The montage lasts as long as the longest list; a shorter one
    (an episode that ended early) holds its last frame. `ncols` defaults to all in one row; empty
    grid cells are black. Labels are drawn in white on a dark strip across the tile's top.
    """
    from PIL import Image, ImageDraw, ImageFont

    if not frame_lists or any(len(fl) == 0 for fl in frame_lists):
        raise ValueError("montage needs at least one non-empty frame list")
    if labels is not None and len(labels) != len(frame_lists):
        raise ValueError(f"{len(labels)} labels for {len(frame_lists)} frame lists")
    h, w = np.shape(frame_lists[0][0])[:2]
    if any(np.shape(f)[:2] != (h, w) for fl in frame_lists for f in fl):
        raise ValueError("all frames of a montage must have one size")
    count = len(frame_lists)
    ncols = count if ncols is None else max(1, min(ncols, count))
    nrows = math.ceil(count / ncols)
    length = max(len(fl) for fl in frame_lists)
    font = ImageFont.load_default(size=max(10, h // 16))
    strip = max(12, h // 16) + 6

    def labelled(frame, label):
        if not label:
            return np.asarray(frame, dtype=np.uint8)
        image = Image.fromarray(np.asarray(frame, dtype=np.uint8))
        draw = ImageDraw.Draw(image, "RGBA")
        draw.rectangle([0, 0, w, strip], fill=(0, 0, 0, 150))
        draw.text((4, 2), label, fill=(255, 255, 255, 255), font=font)
        return np.asarray(image)

    out = []
    for t in range(length):
        canvas = np.zeros((nrows * h, ncols * w, 3), dtype=np.uint8)
        for i, fl in enumerate(frame_lists):
            r, c = divmod(i, ncols)
            canvas[r * h : (r + 1) * h, c * w : (c + 1) * w] = labelled(
                fl[min(t, len(fl) - 1)], labels[i] if labels is not None else ""
            )
        out.append(canvas)
    return out


def select_snapshots(
    episodes: Sequence[int],
    results: Mapping[str, np.ndarray] | None = None,
    at_episodes: Sequence[int] = (),
    best_on: Sequence[str] = (),
) -> list[tuple[int, str]]:
    """(snapshot index, label) pairs for videos: the snapshot nearest each of `at_episodes`, and
    the one with the highest `{task}_mean` for each task in `best_on` (needs `results`).
    Duplicates are kept once, in request order."""
    episodes = np.asarray(episodes)
    chosen: list[tuple[int, str]] = []
    for e in at_episodes:
        i = int(np.argmin(np.abs(episodes - e)))
        chosen.append((i, f"episode {int(episodes[i])}"))
    for task in best_on:
        if results is None or f"{task}_mean" not in results:
            raise ValueError(f"best_on={task!r} needs results with a {task}_mean column")
        i = int(np.nanargmax(results[f"{task}_mean"]))
        chosen.append((i, f"best {task}: episode {int(episodes[i])}"))
    seen, unique = set(), []
    for i, label in chosen:
        if i not in seen:
            seen.add(i)
            unique.append((i, label))
    return unique


def write_snapshot_videos(
    run_dir: str,
    env,
    bank: Bank,
    results: Mapping[str, np.ndarray] | None,
    policy_fn: Callable,
    at_episodes: Sequence[int] = (),
    best_on: Sequence[str] = (),
) -> list[str]:
    """mp4 of each chosen snapshot (`select_snapshots`; policy mean, one episode) and a labelled
    side-by-side montage, in `run_dir`/videos. Nothing chosen: the first, middle and last snapshot."""
    chosen = select_snapshots(bank.episodes, results, at_episodes, best_on)
    if not chosen:
        n = len(bank)
        chosen = select_snapshots(bank.episodes, None, [int(bank.episodes[i]) for i in sorted({0, n // 2, n - 1})])
    os.makedirs(os.path.join(run_dir, "videos"), exist_ok=True)
    fps = 1.0 / env.ctrl_dt
    clips, paths = [], []
    for i, label in chosen:
        frames = rollout_frames(env, policy_fn, take_snapshot(bank.params, i), jax.random.PRNGKey(i))
        path = os.path.join(run_dir, "videos", f"snapshot_{i:04d}_episode_{int(bank.episodes[i])}.mp4")
        write_video(path, frames, fps=fps)
        clips.append(frames)
        paths.append(path)
        print(f"video: {path} ({label})")
    if len(clips) > 1:
        path = os.path.join(run_dir, "videos", "montage.mp4")
        write_video(path, montage(clips, [label for _, label in chosen]), fps=fps)
        paths.append(path)
        print(f"video: {path}")
    return paths


def evaluate_and_film(run_dir: str, env, bank: Bank, policy_fn: Callable, key, args, title: str) -> dict:
    """A run's whole-bank evaluation with a script's flags (`BankEvalArgs` and --eval-rollouts):
    `evaluate_bank`, then with --capture-video the videos (`write_snapshot_videos`). Returns the results."""
    chunk, threshold = args.eval_snapshot_chunk, args.behaviour_novelty_threshold
    results = evaluate_bank(run_dir, env, bank, policy_fn, key, args.eval_rollouts, chunk, title, threshold)
    if args.capture_video:
        write_snapshot_videos(run_dir, env, bank, results, policy_fn, args.video_at_episodes, args.video_best_on)
    return results


def prepare_capture(capture_video: bool) -> None:
    """For --capture-video: headless rendering (MUJOCO_GL=egl unless set), and one line before
    training where the mp4 writer or the offscreen GL it needs is missing."""
    if capture_video:
        os.environ.setdefault("MUJOCO_GL", "egl")
        require_video_writer()
        require_offscreen_gl()
