"""What a Table 1 run writes and prints: the preference-analysis headline first, then the IQL table.

``write_outputs_for(cfg, records, reports=)`` (what the CLI calls after a run): ``write_outputs`` and,
under the paper's protocol (preset paper), ``measured.md`` / ``.json``. ``write_outputs(cfg, records,
reports=)``:
- ``preferences.md``: every reward model's accuracy and COR against every teacher, per task: the
  analysis reports the run just made (``reports``, by task), else ``analysis/<task>/preferences.json``
  (the runner's ``analyze_rewards`` stage writes it; analyses made under other reward settings are
  left out);
- ``table1.{md,csv,tex}`` + ``table1.meta.json`` and ``curves_<task>.png``, titled with the preset;
- ``run_meta(cfg, records)``: the context every output carries (preset, seeds, evaluation episodes, sizes, the
  normalisation references, provenance).
"""
from __future__ import annotations

import pathlib
from typing import Mapping

from prefmmt_jax.table1.config import Table1Config, task_spec
from prefmmt_jax.table1.locations import analysis_dir, results_path, reward_fingerprint
from prefmmt_jax.table1.records import ResultStore, atomic_write_text, current_records, require_one_setting


def references(cfg: Table1Config, records=()) -> dict:
    """task -> how its score is made: success rate, or the (random, expert) returns and their source:
    those the task's records were normalised with (``extra.references``), else the data cache's."""
    from prefmmt_jax.envs import reference_scores
    from prefmmt_jax.errors import PrefMMTInputError
    from prefmmt_jax.paths import data_cache_dir, preset_root

    out = {}
    for task in cfg.tasks:
        spec = task_spec(task)
        if spec.domain == "metaworld":
            out[task] = {"metric": "success"}
            continue
        if spec.domain == "antmaze":
            out[task] = {"metric": "success", "note": "AntMaze: 100 × success rate (references 0 / 1)"}
            continue
        recorded = [r.extra["references"] for r in records if r.task == task and "references" in r.extra]
        if recorded:
            out[task] = {"metric": "normalised", **recorded[-1], "path": None, "note": "as recorded with the runs"}
            continue
        source, path, note = "d4rl", None, None
        if cfg.source_for(task) == "generated":
            path = pathlib.Path(preset_root(cfg.cache_dir or data_cache_dir(), cfg.data_preset)) / \
                reference_scores.REFERENCE_FILE
            if path.is_file():
                source = "ours"
                entry = reference_scores.load_our_references(path).get(reference_scores.reference_family(task), {})
                note = entry.get("note")
        try:
            lo, hi = reference_scores.reference_returns(task, source, path)
            # the file named relative to the data cache (no machine's folders in a written table)
            where = f"{cfg.data_preset}/{reference_scores.REFERENCE_FILE}" if source == "ours" else None
            out[task] = {"metric": "normalised", "source": source, "random": lo, "expert": hi,
                         "path": where, "note": note}
        except PrefMMTInputError as err:
            out[task] = {"metric": "normalised", "source": source, "random": None, "error": str(err)}
    return out


def run_meta(cfg: Table1Config, records=()) -> dict:
    from prefmmt_jax.provenance import provenance
    return {"preset": cfg.preset, "seeds": list(cfg.seeds), "tasks": list(cfg.tasks), "methods": list(cfg.methods),
            "eval_episodes": {t: cfg.eval_schedule(t).episodes for t in cfg.tasks},
            "eval_every": {t: cfg.eval_schedule(t).every for t in cfg.tasks},
            "iql_updates": cfg.iql_updates, "reward_epochs": cfg.reward_epochs, "model_preset": cfg.model_preset,
            "num_query": cfg.num_query, "data_preset": cfg.data_preset,
            "sources": {t: cfg.source_for(t) for t in cfg.tasks},
            "references": references(cfg, records), "provenance": provenance()}


def preference_reports(cfg: Table1Config, reports: Mapping[str, dict] | None = None) -> list[dict]:
    """The analyses of this config's tasks made under its current reward settings: a task's report
    in ``reports`` (made by this run, in memory) or else the one on disk."""
    from prefmmt_jax.analysis.report import REPORT_FILE, load_report

    out = []
    for task in cfg.tasks:
        folder = analysis_dir(cfg, task)
        if reports and task in reports:
            report = dict(reports[task])
        elif (folder / REPORT_FILE).is_file():
            report = load_report(folder / REPORT_FILE)
        else:
            continue
        ctx = dict(report.get("context", {}))
        if ctx.get("reward_fingerprint") == reward_fingerprint(cfg, task) and ctx.get("preset") == cfg.preset:
            report["context"] = dict(ctx, figure_path=str(folder / report.get("figure", "")))
            out.append(report)
    return out


def write_outputs(cfg: Table1Config, records, log=print, reports: Mapping[str, dict] | None = None) -> dict:
    from prefmmt_jax.analysis.report import render_report_summary
    from prefmmt_jax.table1 import plots, render

    require_one_setting(records)   # a seed under two settings would count twice in a cell
    out_dir = pathlib.Path(cfg.results_dir)
    meta = run_meta(cfg, records)
    reports = preference_reports(cfg, reports)
    written = []
    if reports:
        pref_path = out_dir / "preferences.md"
        atomic_write_text(pref_path, render.render_preference_markdown(reports, meta))
        written.append(pref_path)
        log("=" * 100)
        log("Reward models vs teachers on held-out pairs (accuracy, COR; the paper's Fig. 3):")
        for rep in reports:
            log(render_report_summary(rep))
            log(f"figure: {rep['context']['figure_path']}")
        log("=" * 100)
    paths = render.write_tables(records, cfg.tasks, cfg.methods, out_dir, meta=meta)
    pngs = plots.plot_all(records, cfg.tasks, out_dir, meta=meta)
    rows = render.build_rows(records, cfg.tasks, cfg.methods)
    log(render.render_summary(rows, cfg.methods, meta=meta))
    log("wrote " + ", ".join(str(p) for p in written + list(paths.values()) + pngs))
    return {"tables": paths, "plots": pngs, "preferences": written}


def write_outputs_for(cfg: Table1Config, records, log=print, reports: Mapping[str, dict] | None = None) -> dict:
    """Tables, plots and the preference-analysis headline (``write_outputs``); under the paper's
    protocol (preset paper) also ``measured.md`` / ``.json`` of every task's current records."""
    out = write_outputs(cfg, records, log=log, reports=reports)
    if cfg.preset == "paper":
        from prefmmt_jax.table1 import measured
        current = current_records(ResultStore(results_path(cfg)).read(), cfg, log=lambda *_: None)
        out["measured"] = measured.write_measured(current, cfg.results_dir)
        log("wrote " + ", ".join(str(p) for p in out["measured"].values()))
    return out
