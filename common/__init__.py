"""What selmo_mjx.py, rhpo_mjx.py and sacx_mjx.py share, none of it an algorithm: one module a concern.

    io          atomic writes, file digests, a run's CSV tables (timeline, behaviour, learning curve)
    logs        third-party warnings to a run's log file instead of the terminal
    cli         flags, a run's config.json, resume
    stop        how a command ends: one line and an exit status for bad input, a full disk, a signal
    run         the plumbing of a training run: W&B, writers, progress, checkpoint timing
    cpu         what an iteration costs on a CPU, said before a run compiles
    parallel    data parallel over the devices of one host (selmo_mjx.py's replays and actors)
    checkpoint  THE checkpoint format (orbax, checksummed)
    bank        THE snapshot bank of a SelMo run
    evaluate    the batched evaluation protocol, a bank's emergence timeline and behaviour map
    skills      the frozen snapshots an RHPO run draws from a SelMo bank (a phase, or the behaviour map's cover)
    behaviour   behaviour descriptors, novelty, phases, the covering choice of snapshots
    plots       timelines, behaviour maps, learning curves; `python -m common` is their command line
    video       mp4s of snapshots

Imports only run downward (io < logs < cli < cpu < stop < run, checkpoint, bank < behaviour < plots
< evaluate < skills, video), and `import common` loads no JAX: the scripts' `--help` and their flag and resume checks
answer before it. The names below are those the scripts, tests and docs use, e.g.
`common.load_bank(path)` and `common.export_bank(src, dst, stride=10)`.
"""

from common.bank import (
    Bank,
    BankError,
    SKILLS_JSON,
    bank_append,
    bank_check,
    bank_create,
    bank_truncate,
    check_skills_record,
    code_version,
    export_bank,
    load_bank,
    load_policy_bank,
    tree_digest,
    write_skills_record,
)
from common.behaviour import (
    MIN_PHASE_SNAPSHOTS,
    NOVELTY_THRESHOLD,
    auto_skill_indices,
    behaviour_descriptor_names,
    behaviour_distances,
    farthest_point_sampling,
    interval_skill_indices,
    novelty,
    pca_2d,
    segment_phases,
    standardise,
)
from common.checkpoint import (
    CHECKPOINTS,
    CheckpointError,
    checkpoint_to_resume,
    count_iteration,
    curve_state,
    latest_checkpoint,
    no_checkpoint_message,
    restore_checkpoint,
    save_checkpoint,
    seed_checkpoints,
    seed_state,
)
from common.cli import (
    CONFIG_JSON,
    CONFIG_VERSION,
    check_fits,
    check_flags,
    check_track,
    check_run_root,
    check_seeds_and_replay,
    config_args,
    parse_env_config,
    flag,
    flag_text,
    print_ignored,
    ignored_flags,
    learning_starts_note,
    parse_args,
    read_run_config,
    require_wandb,
    resumed_args,
    run_config,
    write_run_config,
)
from common.evaluate import (
    BANK_EVAL_FLAGS,
    BankEvalArgs,
    bank_behaviour,
    episode_end,
    evaluate_bank,
    evaluate_policies,
    evaluate_seeds,
    log_learning_curves,
    mean_policy_fn,
    rollout,
    take_snapshot,
    timeline_scalars,
)
from common.io import (
    BEHAVIOUR_CSV,
    BEHAVIOUR_MAP_PNG,
    FILE_DIGESTS,
    LEARNING_CURVE_COLUMNS,
    LEARNING_CURVE_CSV,
    TIMELINE_CSV,
    TIMELINE_PNG,
    BehaviourTable,
    atomic_replace,
    atomic_write_bytes,
    atomic_write_text,
    file_digest_problem,
    learning_curve_path,
    read_behaviour_csv,
    read_learning_curve_csv,
    read_timeline_csv,
    write_behaviour_csv,
    write_file_digests,
    write_learning_curve_csv,
    write_timeline_csv,
)
from common.logs import THIRD_PARTY_LOG, quiet_third_party
from common import parallel
from common.plots import (
    SMOOTHING_SIGMA,
    aggregate_runs,
    exponential_smooth,
    main,
    parse_run_groups,
    plot_behaviour_map,
    plot_learning_curves,
    plot_timeline,
    smoothing_label,
    timeline_png_size,
)
from common.cpu import cpu_expectation, cpu_iteration_s, duration_text, quick_look
from common.run import (
    CHECKPOINT_EVERY_S,
    NOT_COMPUTATION,
    RUN_FLAGS,
    RunArgs,
    cached_per_computation,
    checkpoint_due,
    compiled,
    env_step_progress,
    eval_due,
    flush_writer,
    keep_redrawing,
    make_env,
    new_run_dirs,
    per_seed,
    session,
    show_progress,
    start_run,
    start_wandb,
    summary_writer,
)
from common.stop import (
    MADE_RUN_DIRS,
    Stopped,
    os_error_text,
    remove_unstarted_run_dirs,
    run_command,
    stop_notice,
    stop_on_signals,
)
from common.skills import PHASE_IGNORES, Skills, load_skills, phase_ignored, phase_interval, stack_skills
from common.video import (
    evaluate_and_film,
    montage,
    offscreen_gl_problem,
    prepare_capture,
    require_offscreen_gl,
    require_video_writer,
    rollout_frames,
    select_snapshots,
    write_snapshot_videos,
    write_video,
)
