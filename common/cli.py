"""The command line of the three scripts: flags, the run's config.json and resume.

    parse_args(Args, argv, script, resumable) -> Args      tyro; with --resume RUN, RUN's config.json
                                                           gives the defaults (`resumable` flags given win)
    write_run_config(run_dir, args) / read_run_config(...) the flags of a run, checked field by field

Data flow of a resume: the command line's `--resume RUN` -> RUN/config.json (`config_args` checks
each value against its field's type) -> the Args a resume runs, with the flags a resume may change
taken from the command line; any other flag given is named on stderr as ignored. Every refusal is
one ValueError line that names its file and says what to do; `common.run_command` prints it as
`SCRIPT: error: ...` and exits with status 1.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
from typing import Any, Callable, Iterable, Literal, Mapping, Sequence

import tyro

from common.io import atomic_write_text


def check_flags(
    args: Any, positive: Sequence[str] = (), non_negative: Sequence[str] = (), unit_interval: Sequence[str] = ()
) -> None:
    """A one-line ValueError naming the first flag of `args` outside its range (None: unset, not checked)."""
    for names, ok, what in (
        (positive, lambda v: v > 0, "be positive"),
        (non_negative, lambda v: v >= 0, "be >= 0"),
        (unit_interval, lambda v: 0 <= v <= 1, "lie in [0, 1]"),
    ):
        for name in names:
            value = getattr(args, name)
            if value is not None and not ok(value):
                raise ValueError(f"--{name.replace('_', '-')} must {what}, got {value}")


def check_fits(args: Any, large: str, *smalls: str) -> None:
    """A one-line ValueError for the first field of `smalls` of `args` that exceeds field `large` (a batch,
    or the trajectories of one collect, and the replay they come from or go into)."""
    limit = getattr(args, large)
    for small in smalls:
        if getattr(args, small) > limit:
            raise ValueError(
                f"{flag(small)} {getattr(args, small)} exceeds {flag(large)} {limit}: lower the one or raise the other"
            )


def flag(field: str) -> str:
    """The command-line flag of an Args field: `num_envs` -> `--num-envs`."""
    return "--" + field.replace("_", "-")


def flag_text(field: str, value: Any) -> str:
    """How the flag of `field` set to `value` is written on a command line."""
    if isinstance(value, bool):
        return flag(field if value else f"no_{field}")
    if isinstance(value, (tuple, list)):
        return f"{flag(field)} {' '.join(map(str, value))}".rstrip()
    return f"{flag(field)} {value}"


_parsed_given: set[str] | None = None  # the fields the last `parse_args` saw on its command line
_given: set[str] | None = None  # those `ignored_flags` names, inside `flags_as_given`


@contextlib.contextmanager
def flags_as_given():
    """Inside, `ignored_flags` names the flags the last `parse_args` saw given, even at their default
    values, instead of those away from their defaults; that record is used once."""
    global _parsed_given, _given
    _given, _parsed_given = _parsed_given, None
    try:
        yield
    finally:
        _given = None


def print_ignored(script: str, lines: Callable[[], Iterable[str]]) -> None:
    """`lines()` (of `ignored_flags`, naming the flags the command line gave) as `SCRIPT: LINE` on stderr."""
    with flags_as_given():
        for line in lines():
            print(f"{script}: {line}", file=sys.stderr)


def ignored_flags(args: Any, fields: Iterable[str], why: str) -> list[str]:
    """One line for each of `fields` given (`flags_as_given`; else set away from its default) that
    the run ignores (`why` says why): a flag the user gave that changes nothing must not look as if it did."""
    default = type(args)()
    given = _given if _given is not None else {f for f in fields if getattr(args, f) != getattr(default, f)}
    return [f"{flag_text(f, getattr(args, f))} is ignored: {why}" for f in fields if f in given]


def _given_fields(cls: type, argv: Sequence[str]) -> set[str]:
    """The fields of `cls` that `argv` names (--name, --name=value, --no-name), in either spelling."""
    names = {f.name for f in dataclasses.fields(cls)}
    tokens = {t[2:].split("=")[0].replace("-", "_") for t in argv if t.startswith("--")}
    return {n for n in names if n in tokens or f"no_{n}" in tokens}


def check_run_root(run_root: str) -> None:
    """A one-line ValueError unless run directories can be made in `run_root` (made if missing):
    checked before anything is built, so that an unusable folder is not found minutes later."""
    path = os.path.abspath(run_root)
    while not os.path.exists(path):
        path = os.path.dirname(path)
    if not os.path.isdir(path):
        raise ValueError(
            f"--run-root {run_root} cannot hold run directories: {path} is not a folder; "
            "pass a folder (one that does not exist yet is made)"
        )
    if not os.access(path, os.W_OK | os.X_OK):
        raise ValueError(
            f"--run-root {run_root} cannot hold run directories: {path} is not writable; pass a folder you can write to"
        )


CONFIG_JSON = "config.json"
"""The flags a run was started with, in its run directory; what --resume continues with."""
CONFIG_VERSION = 2
"""Stamped on every config (`run_config`): one of an older version of selmo-mjx, or unstamped, is not continued."""


def _type_name(hint: Any) -> str:
    return hint.__name__ if isinstance(hint, type) else str(hint).replace("typing.", "")


def _typed(value: Any, hint: Any) -> Any:
    """`value` (read from JSON) as a value of the type `hint`, JSON lists as tuples; a TypeError if
    it is not one. Covers the types Args fields use: bool, int, float, str, Optional, Literal, tuples."""
    import types
    import typing

    origin, params = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in params:
            return None
        for p in params:
            with contextlib.suppress(TypeError):
                if p is not type(None):
                    return _typed(value, p)
    elif origin is Literal:
        if value in params:
            return value
    elif origin is tuple and isinstance(value, (list, tuple)):
        if len(params) == 2 and params[1] is Ellipsis:
            return tuple(_typed(v, params[0]) for v in value)
        if len(value) == len(params):
            return tuple(_typed(v, p) for v, p in zip(value, params))
    elif hint is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    elif hint in (bool, int, str) and type(value) is hint:
        return value
    raise TypeError(f"not {_type_name(hint)}")


def run_config(args: Any) -> dict:
    """The flags of `args` (`resume` left out), stamped with the script that wrote them and CONFIG_VERSION."""
    module = sys.modules[type(args).__module__]  # `__main__` when the script runs as one
    flags = {k: v for k, v in dataclasses.asdict(args).items() if k != "resume"}
    return {"written_by": os.path.basename(module.__file__), "config_version": CONFIG_VERSION, **flags}


def config_args(cls: type, config: Mapping[str, Any], where: str, script: str) -> Any:
    """`cls(**flags)` of a `run_config`, each value checked against its field's type; a one-line
    ValueError naming `where` (the file it came from) for a config of an older version or another
    script, a key that `cls` lacks or misses, and a value of the wrong type."""
    import typing

    config = dict(config)
    written_by, version = config.pop("written_by", None), config.pop("config_version", None)
    if version != CONFIG_VERSION:
        raise ValueError(
            f"{where} was written by {'an older' if (version or 0) < CONFIG_VERSION else 'a newer'} "
            f"version of selmo-mjx, which this one does not continue: start a new run"
        )
    if written_by != script:
        raise ValueError(f"{where} was written by {written_by}, not {script}: use {written_by}")

    def damaged(problem: str) -> ValueError:
        return ValueError(
            f"{where} is damaged: {problem}; correct it (the run logged its flags to TensorBoard as "
            "text) or start a new run"
        )

    types_of = typing.get_type_hints(cls)
    hints = {f.name: types_of[f.name] for f in dataclasses.fields(cls)}
    unknown = sorted(set(config) - set(hints))
    if unknown:
        raise damaged(
            f"it sets {', '.join(unknown[:4])}{' and more' if len(unknown) > 4 else ''}, which {script} does not know"
        )
    values = {}
    for name, value in config.items():
        try:
            values[name] = _typed(value, hints[name])
        except TypeError:
            raise damaged(f"{name} is {value!r}, not of type {_type_name(hints[name])}") from None
    missing = [name for name in hints if name not in values and name != "resume"]  # a config never holds resume
    if missing:
        raise damaged(f"it lacks {', '.join(missing[:4])}{' and more' if len(missing) > 4 else ''}")
    return cls(**values)


def read_run_config(run_dir: str, cls: type, script: str) -> Any:
    """The `cls` that `run_dir`/CONFIG_JSON holds (`config_args`); one-line ValueErrors that name
    the file and what to do."""
    path = os.path.join(run_dir, CONFIG_JSON)
    if not os.path.isfile(path):
        raise ValueError(f"{run_dir} has no {CONFIG_JSON}: pass a run directory that {script} wrote")
    try:
        with open(path) as f:
            config = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(
            f"{path} is damaged ({type(e).__name__}: {e}); restore it from a copy (the run logged its "
            "flags to TensorBoard as text) or start a new run"
        ) from None
    if not isinstance(config, dict):
        raise ValueError(
            f"{path} is damaged (a JSON {type(config).__name__}, not the run's flags); restore it from a "
            "copy (the run logged its flags to TensorBoard as text) or start a new run"
        )
    return config_args(cls, config, path, script)


def write_run_config(run_dir: str, args: Any) -> None:
    """`run_config(args)` as `run_dir`/CONFIG_JSON (atomic): what the run is, and what a later resume
    continues with, the flags that an earlier resume changed included."""
    atomic_write_text(os.path.join(run_dir, CONFIG_JSON), json.dumps(run_config(args), indent=2))


def resumed_args(args: Any, script: str, resumable: Sequence[str]) -> Any:
    """What a resume of `args.resume` runs: its CONFIG_JSON (`read_run_config`), with the
    `resumable` fields of `args`."""
    saved = read_run_config(args.resume, type(args), script)
    return dataclasses.replace(saved, resume=args.resume, **{k: getattr(args, k) for k in resumable})


def parse_args(cls: type, argv: Sequence[str] | None, script: str, resumable: Sequence[str]) -> Any:
    """The `cls` of a command line (tyro; `argv` None: sys.argv). With `--resume RUN` the run's
    CONFIG_JSON gives the defaults: a flag not given keeps the run's value, and a flag given, even
    at its default value, replaces it where it is in `resumable`; any other flag given is ignored,
    with one line on stderr that says so."""
    global _parsed_given
    args = tyro.cli(cls, args=argv)
    _parsed_given = _given_fields(cls, sys.argv[1:] if argv is None else argv)
    if args.resume is None:
        return args
    saved = read_run_config(args.resume, cls, script)
    given = tyro.cli(cls, args=argv, default=dataclasses.replace(saved, resume=args.resume))
    kept = {}
    for f in dataclasses.fields(cls):
        value, old = getattr(given, f.name), getattr(saved, f.name)
        if f.name not in (*resumable, "resume") and value != old:
            print(
                f"{script}: {flag_text(f.name, value)} is ignored: {args.resume} continues with its own "
                f"{flag_text(f.name, old)} ({flag('resume')} in --help lists the flags a resume may change)",
                file=sys.stderr,
            )
            kept[f.name] = old
    return dataclasses.replace(given, **kept)


def check_seeds_and_replay(args: Any) -> None:
    """The checks rhpo_mjx and sacx_mjx share (their Args name these fields alike)."""
    check_fits(args, "replay_size", "batch_size", "num_envs")
    check_track(args)


def check_track(args: Any) -> None:
    """--track logs one run per process, and only where W&B is installed."""
    if args.track and args.num_seeds > 1:  # W&B's TensorBoard sync follows one run per process
        raise ValueError(
            "--track logs one W&B run per process: use --num-seeds 1 with --track "
            "(TensorBoard gets every seed's logs either way)"
        )
    if args.track:
        require_wandb()


def require_wandb() -> None:
    """Refuse --track before a run directory exists where W&B is not installed (an optional extra)."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ValueError(
            '--track needs the wandb package: pip install -e ".[track]" (or leave --track off; '
            "TensorBoard logs are written either way)"
        ) from None


def parse_env_config(items: Sequence[str]) -> dict:
    """{key: value} of KEY=VALUE strings, each value read as JSON (a bare word stays a string)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--env-config {item!r} is not KEY=VALUE (e.g. wide_observation_bounds=true)")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def learning_starts_note(args: Any) -> list[str]:
    """The line for a --learning-starts that --replay-size caps (rhpo_mjx, sacx_mjx), or none."""
    if args.learning_starts <= args.replay_size:
        return []
    return [
        f"--learning-starts {args.learning_starts} exceeds --replay-size {args.replay_size}: the learner "
        "starts once the replay is full"
    ]
