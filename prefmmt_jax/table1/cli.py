"""``prefmmt-table1 [--quick] [--seeds 0,1] [--tasks a,b] [--methods X,Y]`` (``python -m prefmmt_jax.table1.cli``)

Runs (or resumes) Table 1 and writes ``results/table1.{jsonl,md,csv,tex}`` and per-task learning
curves.  ``--quick`` is the small CPU preset (``make reproduce-table1 QUICK=1``); the default is the
paper's protocol.  Data: ``--data_source auto`` uses the real D4RL HDF5 files + PT's human labels
when both ``--d4rl_dir`` (or ``D4RL_DATASET_DIR``) and ``--labels_dir`` are given, else the
project's own generated datasets and labels; MetaWorld rows always use generated data.
``--render_only`` rebuilds the tables and plots from the records without training.
A banner names the preset first (QUICK: a smoke test, not comparable to the paper); at the end the
reward models' agreement with the teachers (``results/preferences.md``, ``results/analysis/``)
is printed before the IQL table.
"""
from __future__ import annotations

import json
import os
import sys
import time

from prefmmt_jax import cli_common as cli
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.table1 import config as tcfg

METRIC_COLUMNS = ("task", "method", "seed", "step", "score", "mean_return", "success_rate", "wall_time")
# each seed is a reward model and an IQL / CPL run per (task, method), vmapped together: far more
# than the paper's 5 is a mistyped list, not a table
MAX_SEEDS = 100


def build_parser() -> cli.Parser:
    p = cli.Parser("prefmmt-table1", description=__doc__)
    p.add_argument("--quick", action="store_true", help="small CPU preset (a few tasks, tiny models)")
    p.add_argument("--seeds", **cli.list_arg(cli.seed_type, "seed", max_len=MAX_SEEDS, distinct=True), default=None,
                   help=f"seeds, e.g. 0,1,2,3,4 (distinct, 0..{cli.SEED_MAX}, at most {MAX_SEEDS}); None: the preset's")
    p.add_argument("--tasks", **cli.list_arg(str, "task", distinct=True), default=None,
                   help=f"tasks, e.g. hopper-medium-replay,drawer-open (known: {', '.join(tcfg.TASKS)})")
    p.add_argument("--methods", **cli.list_arg(str, "method", distinct=True), default=None,
                   help=f"methods (known: {', '.join(tcfg.METHODS)})")
    p.add_argument("--results_dir", default=None, type=cli.dir_or_creatable,
                   help="where table1.jsonl and the tables go; None: results/paper_protocol (quick: results)")
    p.add_argument("--data_source", choices=tcfg.SOURCES, default=None, help="where the data come from; None: auto")
    p.add_argument("--data_preset", default=None,
                   help="preset of the generated datasets (tiny | full | paper); None: quick tiny, else paper")
    p.add_argument("--d4rl_dir", default=None, type=cli.existing_dir,
                   help="folder of D4RL HDF5 files or Minari datasets named by D4RL id; None: $D4RL_DATASET_DIR")
    p.add_argument("--labels_dir", default=None, type=cli.folder_path,   # a missing one: validate's check
                   help="folder of PT's human labels (<id>/) or Uni-RLHF's (<id>_human_labels/)")
    p.add_argument("--trust_pickle", action="store_true", help="allow reading PT's pickled label files")
    p.add_argument("--accept_off_card", action="store_true",
                   help="run on generated data whose data card fails (otherwise an error); every record "
                        "made on it carries extra.data_card and measured.md marks its row")
    cli.add_cache_dir(p)
    p.add_argument("--iql_updates", type=cli.positive_int, default=None, help="IQL updates per run; None: the preset's")
    p.add_argument("--reward_epochs", type=cli.positive_int, default=None,
                   help="reward-model epochs; None: the preset's")
    p.add_argument("--seq_len", type=cli.positive_int, default=None,
                   help="relabel window length; None: the paper's 100 (PT's code default is 25)")
    p.add_argument("--pt_weighted_sum", **cli.bool_arg(), default=None,
                   help="PT column with the preference-attention layer; None: true (PT's README: false)")
    p.add_argument("--cpl_gaussian", action="store_true",
                   help="CPL scores segments with the Gaussian log-density, not CPL's deterministic actor")
    p.add_argument("--cpl_batch_size", type=cli.positive_int, default=None,
                   help="CPL pairs per update; None: 96 (CPL's)")
    p.add_argument("--iql_compute_dtype", choices=tcfg.IQL_DTYPES, default=None,
                   help="IQL's dense layers (bfloat16: faster on a GPU, other numbers)")
    p.add_argument("--iql_adam_moments", choices=tcfg.IQL_DTYPES, default=None,
                   help="IQL's Adam moments (bfloat16: stochastic rounding, faster when vmapped)")
    p.add_argument("--reward_compute_dtype", choices=tcfg.REWARD_DTYPES, default=None,
                   help="the reward models' compute dtype (bfloat16: faster on a GPU, other numbers)")
    p.add_argument("--render_only", action="store_true", help="only rebuild tables/plots from the records")
    p.add_argument("--jobs", type=cli.positive_int, default=None,
                   help="run the tasks as up to N concurrent slices, one process each (table1.jobs); "
                        "None: 2 with --quick (its 2 CPU cores), else 1")
    p.add_argument("--rewards_only", action="store_true",
                   help="only train the pending runs' reward models (a slice beside another of the same task)")
    p.add_argument("--slice_config", default=None, type=cli.existing_file,
                   help="run the slice whose config a --jobs run wrote (<results>/logs/<slice>.config.json) "
                        "instead of a config from flags")
    p.add_argument("--no_outputs", action="store_true",
                   help="write records, not the tables (a slice of a larger run: --render_only at the end)")
    p.add_argument("--no_progress", action="store_true", help="no progress bars")
    cli.add_logger(p)
    p.add_argument("--no_compile_cache", action="store_true",
                   help="do not use jax's persistent compilation cache (<data cache>/jax_cache)")
    return p


# the flags that make the config (what --slice_config replaces)
CONFIG_FLAGS = ("quick", "seeds", "tasks", "methods", "results_dir", "data_source", "data_preset", "d4rl_dir",
                "labels_dir", "trust_pickle", "accept_off_card", "cache_dir", "iql_updates", "reward_epochs",
                "seq_len", "pt_weighted_sum", "cpl_gaussian", "cpl_batch_size", "iql_compute_dtype",
                "iql_adam_moments", "reward_compute_dtype")


def slice_config(path: str) -> tcfg.Table1Config:
    """The config a --jobs parent handed a slice (``jobs.write_slice_config``)."""
    try:
        with open(path, "r", encoding="utf-8") as handle:
            d = json.load(handle)
    except (OSError, ValueError) as err:
        raise PrefMMTInputError(f"cannot read the slice config ({err})", file=path, field="table1",
                                expected="the JSON a --jobs run writes") from err
    if not isinstance(d, dict) or not isinstance(d.get("table1"), dict):
        raise PrefMMTInputError("no Table 1 config in it", file=path, field="table1",
                                expected='{"table1": {...Table1Config fields...}}')
    return tcfg.Table1Config.from_dict(d["table1"], file=path)


def config_from_args(args) -> tcfg.Table1Config:
    if getattr(args, "slice_config", None):
        return slice_config(args.slice_config)
    overrides = {}
    for name in ("seeds", "tasks", "methods"):
        value = getattr(args, name)
        if value is not None:
            if name == "tasks":
                value = tuple(tcfg.task_spec(t).name for t in value)
            overrides[name] = value
    for name in ("results_dir", "data_source", "data_preset", "labels_dir", "cache_dir",
                 "iql_updates", "reward_epochs", "seq_len", "iql_compute_dtype", "iql_adam_moments",
                 "reward_compute_dtype", "cpl_batch_size"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    if args.pt_weighted_sum is not None:
        overrides["pt_weighted_sum"] = bool(args.pt_weighted_sum)
    if args.cpl_gaussian:
        overrides["cpl_deterministic"] = False
    d4rl_dir = args.d4rl_dir or os.environ.get("D4RL_DATASET_DIR")
    if d4rl_dir:
        overrides["d4rl_dir"] = d4rl_dir
    if args.trust_pickle:
        overrides["trust_pickle"] = True
    if args.accept_off_card:
        overrides["accept_off_card"] = True
    return tcfg.preset_config("quick" if args.quick else "paper", **overrides)


def validate(args) -> None:
    """What needs several flags together, before any work: the config itself (tasks, methods, the
    data source of every row), modes that exclude each other, and notes on flags the run ignores."""
    from prefmmt_jax.generate.presets import PRESETS
    if args.data_preset is not None and args.data_preset not in PRESETS:
        raise cli.flag_error("--data_preset", f"unknown preset {args.data_preset!r}",
                             expected=" | ".join(sorted(PRESETS)))
    if args.slice_config:
        given = [f for f in CONFIG_FLAGS if getattr(args, f) not in (None, False)]
        if given:
            raise cli.flag_error("--slice_config", f"given with --{given[0]} (the file holds the whole config)",
                                 expected="--slice_config alone, or the flags without it")
    cfg = config_from_args(args)
    if len(set(cfg.tasks)) != len(cfg.tasks):     # e.g. hopper-medium-replay and hopper-medium-replay-v2
        raise cli.flag_error("--tasks", f"a task named twice: {', '.join(args.tasks)}", expected="distinct tasks")
    sources = {t: cfg.source_for(t) for t in cfg.tasks}   # pt_d4rl without its folders stops here
    if args.render_only:
        for flag in ("rewards_only", "no_outputs"):   # both promise work --render_only never does
            if getattr(args, flag):
                raise cli.flag_error(f"--{flag}", "cannot go with --render_only (it trains nothing and "
                                                  "writes only the tables)", expected=f"one of --{flag}, --render_only")
    else:
        from prefmmt_jax.table1.stages import check_label_sources
        check_label_sources(cfg)   # a named label folder that cannot serve a row stops before any training
    # errors above, notes below: a refused command line prints one line only
    if args.render_only and args.jobs is not None:
        cli.note_ignored("--jobs", "under --render_only", "the tables are rebuilt in this process")
    preset_words = "under --quick" if args.quick and args.data_source is None else (
        f"with --data_source {cfg.data_source}" if cfg.data_source == "generated" else
        "without --labels_dir" if not cfg.labels_dir else "for these tasks")
    if args.d4rl_dir and "pt_d4rl" not in sources.values():
        why = ("its rows run on generated data; --data_source pt_d4rl with --labels_dir reads D4RL files"
               if cfg.data_source == "generated" else
               "D4RL files are read only together with PT's labels: add --labels_dir"
               if not cfg.labels_dir else "no selected task has D4RL data")
        cli.note_ignored("--d4rl_dir", preset_words, why)
    if args.trust_pickle and not cfg.labels_dir:
        cli.note_ignored("--trust_pickle", "without --labels_dir", "only label files given there are unpickled")
    if args.accept_off_card and "generated" not in sources.values():
        cli.note_ignored("--accept_off_card", "for these tasks", "every selected row reads D4RL files")
    if args.data_preset is not None and "generated" not in sources.values():
        cli.note_ignored("--data_preset", "for these tasks", "every selected row reads D4RL files")


def enable_compile_cache(cfg: tcfg.Table1Config) -> str:
    """Reuse compiled XLA programs across runs and resumes (a resumed sweep skips most compiles)."""
    import jax
    from prefmmt_jax.paths import data_cache_dir
    root = cfg.cache_dir or os.fspath(data_cache_dir())
    path = os.path.join(root, "jax_cache")
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


def main(argv=None) -> int:
    return cli.run_main(build_parser(), run, argv, validate=validate)


def run(args) -> int:
    from prefmmt_jax.parallel import is_main_process, maybe_initialize_distributed
    distributed = maybe_initialize_distributed()
    cfg = config_from_args(args)
    if not args.no_compile_cache:
        enable_compile_cache(cfg)
    from prefmmt_jax.table1 import outputs, runner
    log = print if is_main_process() else (lambda *_: None)
    if args.render_only:
        outputs.write_outputs_for(cfg, runner.selected_records(cfg), log=log)
        return 0
    jobs = args.jobs if args.jobs is not None else (2 if args.quick else 1)
    from prefmmt_jax.table1.render import banner_lines, table_title
    from prefmmt_jax.table1.stages import real_stages
    from prefmmt_jax.tracking import RunTracker
    banner = {"preset": cfg.preset, "seeds": list(cfg.seeds), "iql_updates": cfg.iql_updates,
              "reward_epochs": cfg.reward_epochs, "model_preset": cfg.model_preset, "num_query": cfg.num_query,
              "eval_episodes": {t: cfg.eval_schedule(t).episodes for t in cfg.tasks},
              "curve_episodes": cfg.curve_episodes()}
    if not (args.rewards_only or args.no_outputs):
        log("\n".join(["#" * 100, table_title(banner), *banner_lines(banner), "#" * 100]))
    t0 = time.time()
    tracked = dict(backend=args.logger, columns=METRIC_COLUMNS, project=args.wandb_project,
                   name=f"table1-{cfg.preset}", enabled=is_main_process())
    if jobs > 1 and not distributed:      # several hosts already split the work (parallel.py)
        from prefmmt_jax.table1 import jobs as table_jobs
        slices = table_jobs.plan_slices(cfg, jobs)
        log(f"Table 1 ({cfg.preset}): {len(slices)} slices, {jobs} at a time, logs in "
            f"{os.path.join(cfg.results_dir, 'logs')}")
        options = [f"--{f}" for f in ("no_compile_cache",) if getattr(args, f)]
        options += ["--logger", args.logger] if args.logger else []
        options += ["--wandb_project", args.wandb_project] if args.wandb_project else []
        code = table_jobs.run_slices(slices, jobs, cfg.results_dir, emit=log, options=options)
        if code != 0:
            return code
        with RunTracker(cfg.results_dir, {"table1": cfg.to_dict()}, **tracked):   # the whole run's config.json
            outputs.write_outputs_for(cfg, runner.selected_records(cfg), log=log)
    else:
        with RunTracker(cfg.results_dir, {"table1": cfg.to_dict()}, **tracked) as tracker:
            runner.run_table1(cfg, real_stages(on_eval=tracker.log), progress=not args.no_progress, log=log,
                              write_outputs=None if args.no_outputs else outputs.write_outputs_for,
                              rewards_only=args.rewards_only)
    log(f"Table 1 ({cfg.preset}){' reward models' if args.rewards_only else ''} done in {time.time() - t0:.0f} s")
    return 0



if __name__ == "__main__":
    sys.exit(main())
