"""Table 1 from result records: mean +- std over seeds per cell, domain averages, the paper apart.

A cell is our mean ± std over seeds (population std, ddof 0); a cell of one seed reads ``14.04 (n=1)``.
A domain average is computed as in the paper: mean of the task means and mean of the task stds, over
the tasks of that domain that have results. The paper's numbers sit beside ours (``ours (paper)``)
only on rows run on the paper's data (D4RL + PT's human labels); rows on data generated here show
ours alone, and the paper's numbers for them go into a block of their own, labelled as such.
The best preference-learning method of a row (the oracle IQL excluded) is bold only when every
compared cell has at least ``MIN_SEEDS_FOR_BEST`` seeds (tied best: all bold; all tie: none).
``meta`` (preset, seeds, evaluation episodes, normalisation references, provenance) titles every
output and is printed with it: the QUICK preset says that it is a smoke test.
"""
from __future__ import annotations

import csv
import io
import pathlib
from dataclasses import dataclass

import numpy as np

from prefmmt_jax.table1.config import (DOMAIN_TITLES, DOMAINS, METHODS, ORACLE, task_spec)
from prefmmt_jax.table1.paper_table1 import paper_average, paper_cell
from prefmmt_jax.table1.records import ResultRecord, atomic_write_text


MIN_SEEDS_FOR_BEST = 3      # below this many seeds a "best" method is noise; none is marked
PAPER_DATA = "pt_d4rl"      # the rows whose data are the paper's


@dataclass(frozen=True)
class Cell:
    mean: float
    std: float
    n: int              # seeds (task rows) or tasks (average rows)
    min_seeds: int = 0  # the fewest seeds behind the cell (task rows: n)


@dataclass(frozen=True)
class Row:
    name: str                        # task name or domain key
    title: str
    domain: str
    is_average: bool
    cells: dict                      # method -> Cell (ours; missing when no results)
    paper: dict                      # method -> (mean, std) or absent
    source: str = ""
    best: tuple = ()                 # best preference method(s) by our mean (ties: all of them,
                                     # none when every method ties)


def _best(cells: dict) -> tuple:
    contenders = {m: c.mean for m, c in cells.items() if m != ORACLE and np.isfinite(c.mean)}
    if not contenders or min(cells[m].min_seeds for m in contenders) < MIN_SEEDS_FOR_BEST:
        return ()
    top = max(contenders.values())
    best = tuple(m for m in METHODS if m in contenders and contenders[m] >= top - 1e-9)
    # a row where every method ties (e.g. all 0 % success) has no best method
    return () if len(best) == len(contenders) and len(best) > 1 else best


def build_rows(records: list[ResultRecord], tasks, methods=METHODS) -> list[Row]:
    """Task rows in the order given, each domain followed by its average row."""
    methods = tuple(m for m in METHODS if m in methods)
    by_cell: dict[tuple[str, str], list[float]] = {}
    sources: dict[str, set] = {}
    for r in records:
        by_cell.setdefault((r.task, r.method), []).append(r.score)
        sources.setdefault(r.task, set()).add(r.source)
    specs = [task_spec(t) for t in tasks]
    rows: list[Row] = []
    for domain in DOMAINS:
        dom_specs = [s for s in specs if s.domain == domain]
        if not dom_specs:
            continue
        task_rows = []
        for spec in dom_specs:
            cells = {}
            for m in methods:
                scores = by_cell.get((spec.name, m))
                if scores:
                    cells[m] = Cell(float(np.mean(scores)), float(np.std(scores)), len(scores), len(scores))
            paper = {m: paper_cell(spec.name, m) for m in methods if paper_cell(spec.name, m)}
            src = "+".join(sorted(sources.get(spec.name, ()))) or "-"
            row = Row(spec.name, spec.title, domain, False, cells, paper, src, _best(cells))
            task_rows.append(row)
        rows.extend(task_rows)
        avg_cells = {}
        for m in methods:
            have = [r.cells[m] for r in task_rows if m in r.cells]
            if have:
                avg_cells[m] = Cell(float(np.mean([c.mean for c in have])),
                                    float(np.mean([c.std for c in have])), len(have),
                                    min(c.min_seeds for c in have))
        # the paper's own average row covers all 4 tasks of the domain; for a sub-table the
        # paper's number beside ours is the same average taken over the same tasks
        if len(dom_specs) == 4:
            paper_avg = {m: paper_average(domain, m) for m in methods if paper_average(domain, m)}
        else:
            paper_avg = {}
            for m in methods:
                cells = [paper_cell(s.name, m) for s in dom_specs]
                if all(cells):
                    paper_avg[m] = (float(np.mean([c[0] for c in cells])), float(np.mean([c[1] for c in cells])))
        avg_source = "+".join(sorted({r.source for r in task_rows}))
        rows.append(Row(domain, DOMAIN_TITLES[domain], domain, True, avg_cells, paper_avg, avg_source,
                        _best(avg_cells)))
    return rows


def _fmt(mean_std) -> str:
    if mean_std is None:
        return "–"
    mean, std = mean_std
    return f"{mean:.2f} ± {std:.2f}"


def _ours(cell: Cell | None, digits: int = 2, pm: str = " ± ") -> str:
    if cell is None:
        return "–"
    if (cell.min_seeds or cell.n) == 1:     # one seed (an average: tasks of one seed): no std to show
        return f"{cell.mean:.{digits}f} (n=1)"
    return f"{cell.mean:.{digits}f}{pm}{cell.std:.{digits}f}"


def _paper_beside(row: Row) -> bool:
    """The paper's number goes into our cell only on rows run on the paper's data."""
    return row.source == PAPER_DATA


def _cell_text(row: Row, m: str) -> tuple[str, str]:
    ours_s = _ours(row.cells.get(m))
    paper_s = _fmt(row.paper.get(m)) if m in row.paper else "–"
    return ours_s, paper_s


def _heading(m: str) -> str:
    return "IQL (task reward)" if m == ORACLE else m


def _source_line(rows: list[Row]) -> str:
    parts = []
    for r in rows:
        if r.is_average:
            continue
        label = {"generated": "generated (this project's data and labels)",
                 "pt_d4rl": "D4RL + PT human labels"}.get(r.source, r.source)
        parts.append(f"{r.name}: {label}")
    return "Data source per task — " + "; ".join(parts) + "."


# ----------------------------------------------------------------------------- context
PRESET_NOTES = {
    "quick": ("QUICK preset: a smoke test of the whole pipeline on small data generated here (tiny reward "
              "models, short IQL runs, few seeds and evaluation episodes). Its numbers show that every "
              "stage runs; they are NOT comparable to the paper's, and are not a reproduction."),
    "paper": "The paper's protocol (PT's sizes, 1M IQL updates, 5 seeds).",
}


def table_title(meta: dict | None) -> str:
    preset = (meta or {}).get("preset")
    if preset == "quick":
        return "Table 1, QUICK preset (smoke test: not comparable to the paper)"
    return f"Table 1, {preset} preset" if preset else "Table 1"


def banner_lines(meta: dict | None) -> list[str]:
    """What the run was: preset note, seeds, evaluation episodes, sizes."""
    if not meta:
        return []
    lines = [PRESET_NOTES.get(meta.get("preset"), f"Preset {meta.get('preset')}.")]
    seeds = meta.get("seeds") or []
    eps = meta.get("eval_episodes") or {}
    curve = meta.get("curve_episodes") or {}
    eps_text = ", ".join(f"{t}: {n}" + (f" ({curve[t]} at the curve's other points)" if t in curve else "")
                         for t, n in eps.items())
    lines.append(f"Seeds: {', '.join(map(str, seeds))} ({len(seeds)}); evaluation episodes per evaluation: "
                 f"{eps_text or '–'}; IQL updates: {meta.get('iql_updates')}; reward-model epochs: "
                 f"{meta.get('reward_epochs')} ({meta.get('model_preset')} models); queries: {meta.get('num_query')}.")
    return lines


def reference_lines(meta: dict | None) -> list[str]:
    """The random / expert returns behind each normalised score."""
    refs = (meta or {}).get("references") or {}
    out = []
    for task, ref in refs.items():
        if ref.get("metric") == "success":
            out.append(f"{task}: success rate (%), no normalisation.")
        elif ref.get("random") is None:
            out.append(f"{task}: normalised with {ref.get('source')} references ({ref.get('error', 'not found')}).")
        else:
            origin = {"d4rl": "D4RL's REF_MIN/REF_MAX", "ours": "measured in our environments"}.get(
                ref.get("source"), ref.get("source"))
            note = f" {ref['note']}" if ref.get("note") else ""
            out.append(f"{task}: 100 × (return − {ref['random']:.2f}) / ({ref['expert']:.2f} − {ref['random']:.2f}), "
                       f"{origin}.{note}")
    return out


def provenance_line(meta: dict | None) -> str:
    p = (meta or {}).get("provenance")
    if not p:
        return ""
    libs = ", ".join(f"{k} {v}" for k, v in sorted((p.get("libraries") or {}).items()))
    parts = [f"prefmmt_jax {p.get('package_version')}, commit {p.get('commit') or 'unknown'}", libs,
             f"Python {p.get('python')}", p.get("device"), p.get("timestamp")]
    return "; ".join(str(x) for x in parts if x) + "."


def _paper_rows(rows: list[Row]) -> list[Row]:
    return [r for r in rows if not _paper_beside(r) and r.paper]


# ----------------------------------------------------------------------------- renderers
def render_markdown(rows: list[Row], methods=METHODS, title: str | None = None, meta: dict | None = None) -> str:
    methods = tuple(m for m in METHODS if m in methods)
    head = ["task", "source"] + [_heading(m) for m in methods]
    out = [f"# {title or table_title(meta)}", ""]
    out += [f"> {line}" for line in banner_lines(meta)] + ([""] if meta else [])
    out += ["Each cell: **ours**, mean ± std over seeds (one seed: the value and `n=1`); on rows run on the "
            "paper's data, the paper's mean ± std (5 runs, 100 human queries) follows in brackets. "
            "D4RL rows: normalised score; MetaWorld rows: success rate (%). "
            f"Bold: best preference-learning method of the row by our mean (oracle IQL excluded), marked "
            f"only with at least {MIN_SEEDS_FOR_BEST} seeds per cell.", "",
            "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = []
        for m in methods:
            ours, paper = _cell_text(r, m)
            if m in r.best:
                ours = f"**{ours}**"
            cells.append(f"{ours} ({paper})" if _paper_beside(r) else ours)
        name = f"**{r.title}**" if r.is_average else r.name
        out.append("| " + " | ".join([name, r.source if not r.is_average else ""] + cells) + " |")
    out += ["", _source_line(rows), ""]
    seeds = sorted({c.n for r in rows if not r.is_average for c in r.cells.values()})
    if seeds:
        out.append(f"Seeds per cell: {', '.join(map(str, seeds))}.")
    paper_rows = _paper_rows(rows)
    if paper_rows:
        out += ["", "## The paper's numbers for the rows above (on ITS data: D4RL + PT's human labels; "
                "MetaWorld: the paper's unreleased human labels)", "",
                "Not the data of our rows above, so not a like-for-like comparison.", "",
                "| row | " + " | ".join(_heading(m) for m in methods) + " |", "|" + "---|" * (len(methods) + 1)]
        for r in paper_rows:
            name = f"**{r.title}**" if r.is_average else r.name
            out.append("| " + " | ".join([name] + [_fmt(r.paper.get(m)) for m in methods]) + " |")
    refs = reference_lines(meta)
    if refs:
        out += ["", "## Normalisation references", ""] + [f"- {line}" for line in refs]
    prov = provenance_line(meta)
    if prov:
        out += ["", f"Made by {prov}"]
    return "\n".join(out) + "\n"


def render_csv(rows: list[Row], methods=METHODS) -> str:
    """One line per row; the context (preset, seeds, references, provenance) is in the side JSON."""
    methods = tuple(m for m in METHODS if m in methods)
    buf = io.StringIO()
    w = csv.writer(buf)
    header = ["row", "domain", "is_average", "source", "best_preference_method"]
    for m in methods:
        header += [f"{m}_mean", f"{m}_std", f"{m}_n", f"{m}_paper_mean", f"{m}_paper_std"]
    w.writerow(header)
    for r in rows:
        line = [r.name, r.domain, int(r.is_average), r.source, "|".join(r.best)]
        for m in methods:
            c = r.cells.get(m)
            p = r.paper.get(m)
            line += [f"{c.mean:.4f}" if c else "", f"{c.std:.4f}" if c else "", c.n if c else 0,
                     f"{p[0]:.2f}" if p else "", f"{p[1]:.2f}" if p else ""]
        w.writerow(line)
    return buf.getvalue()


def _tex_escape(s: str) -> str:
    return s.replace("_", r"\_").replace("&", r"\&").replace("%", r"\%")


def _tex_cell(cell: Cell | None) -> str:
    return _ours(cell, pm=" $\\pm$ ") if cell else "--"


def _tex_table(rows: list[Row], methods, cell_fn) -> list[str]:
    cols = "l" + "c" * len(methods)
    head = " & ".join(["Task"] + [_heading(m) for m in methods])
    out = [r"\begin{tabular}{" + cols + "}", r"\toprule", head + r" \\", r"\midrule"]
    for i, r in enumerate(rows):
        name = _tex_escape(r.title if r.is_average else r.name)
        if r.is_average:
            name = r"\textbf{" + name + "}"
        out.append(" & ".join([name] + [cell_fn(r, m) for m in methods]) + r" \\")
        if r.is_average and i < len(rows) - 1:      # no empty rule before \bottomrule
            out.append(r"\midrule")
    return out + [r"\bottomrule", r"\end{tabular}"]


def render_tex(rows: list[Row], methods=METHODS, meta: dict | None = None) -> str:
    methods = tuple(m for m in METHODS if m in methods)

    def ours(r, m):
        text = _tex_cell(r.cells.get(m))
        if m in r.best:
            text = r"\textbf{" + text + "}"
        p = r.paper.get(m)
        return text + (f" ({p[0]:.2f} $\\pm$ {p[1]:.2f})" if p and _paper_beside(r) else "")

    out = [f"% {table_title(meta)}"] + [f"% {line}" for line in banner_lines(meta)]
    out += [f"% Ours; paper in brackets only on rows run on its data. Bold: best preference method per row "
            f"(oracle excluded), with at least {MIN_SEEDS_FOR_BEST} seeds."]
    out += _tex_table(rows, methods, ours)
    out.append("% " + _source_line(rows))
    paper_rows = _paper_rows(rows)
    if paper_rows:
        out += ["", "% The paper's numbers for the rows above, on ITS data (D4RL + PT's human labels; "
                "MetaWorld: its own labels): not a like-for-like comparison."]
        out += _tex_table(paper_rows, methods, lambda r, m: _fmt(r.paper.get(m)).replace("±", "$\\pm$")
                          if r.paper.get(m) else "--")
    out += [f"% {line}" for line in reference_lines(meta)]
    prov = provenance_line(meta)
    if prov:
        out.append(f"% Made by {prov}")
    return "\n".join(out) + "\n"


def render_summary(rows: list[Row], methods=METHODS, meta: dict | None = None) -> str:
    """A compact fixed-width table for the terminal: ours; (paper) only on rows run on its data."""
    methods = tuple(m for m in METHODS if m in methods)
    names = [r.title if r.is_average else r.name for r in rows]
    w0 = max([4] + [len(n) for n in names])
    lines = [table_title(meta)] + banner_lines(meta) if meta else []
    lines.append(" ".join([f"{'task':<{w0}}"] + [f"{m:>22}" for m in methods]))
    for r, n in zip(rows, names):
        cells = []
        for m in methods:
            c = r.cells.get(m)
            p = r.paper.get(m) if _paper_beside(r) else None
            mark = "*" if m in r.best else ""
            s = (mark + _ours(c, 1, "±") if c else "–") + (f" ({p[0]:5.1f})" if p else "        ")
            cells.append(f"{s:>22}")   # the marker sits on its own number, never in the gap
        lines.append(" ".join([f"{n:<{w0}}"] + cells))
    lines.append(f"*score: best preference method of the row (ours; marked from {MIN_SEEDS_FOR_BEST} seeds on); "
                 "(paper mean) on rows run on the paper's data")
    paper_rows = _paper_rows(rows)
    if paper_rows:
        lines.append("The paper's means for the rows above, on ITS data (not like-for-like):")
        for r in paper_rows:
            name = r.title if r.is_average else r.name
            lines.append(" ".join([f"{name:<{w0}}"] + [f"{r.paper[m][0]:>22.1f}" if m in r.paper else f"{'–':>22}"
                                                        for m in methods]))
    lines += ["Normalisation: " + line for line in reference_lines(meta)]
    return "\n".join(lines)


def render_preference_markdown(reports: list[dict], meta: dict | None = None) -> str:
    """The preference-analysis headline: accuracy and COR of every reward model against every teacher,
    one table per task (``prefmmt_jax.analysis.report`` JSON)."""
    from prefmmt_jax.analysis.report import report_rows, teacher_agreement_lines
    preset = f", {(meta or {}).get('preset')} preset" if (meta or {}).get("preset") else ""
    out = [f"# Reward models: agreement with the teachers on held-out pairs (the paper's Fig. 3{preset})", ""]
    out += [f"> {line}" for line in banner_lines(meta)] + ([""] if meta else [])
    out += ["acc: share of pairs whose predicted label (1 first, 0 second, -1 indecision when |P − 0.5| ≤ band) "
            "equals the teacher's; COR: Pearson correlation of the teacher's and the predicted labels "
            "(coded 1 / 0.5 / 0 for first / indecision / second; n/a when one side is constant, e.g. a model "
            "whose P stays inside the band); decisive acc: on the pairs the teacher decided, the share where "
            "the model scores the teacher's choice higher (the training loop's eval accuracy). The synthetic "
            "teacher is non-Markovian, the scripted one is PT's sum of task rewards.", ""]
    for rep in reports:
        header, rows = report_rows(rep)
        out += [f"## {rep['title']}", "", f"Pairs: {rep['pairs']}; indecision band ±{rep['indecision_band']}; "
                f"figure: `{rep['context'].get('figure_path', rep.get('figure'))}`.", "",
                "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        out += ["| " + " | ".join(r) + " |" for r in rows] + [""]
        agreeing = teacher_agreement_lines(rep)
        out += [f"{line[0].upper()}{line[1:]}." for line in agreeing] + ([""] if agreeing else [])
    prov = provenance_line(meta)
    if prov:
        out.append(f"Made by {prov}")
    return "\n".join(out) + "\n"


def write_tables(records, tasks, methods, out_dir, stem="table1", meta: dict | None = None) -> dict:
    """Write ``<stem>.md/.csv/.tex`` (+ ``<stem>.meta.json`` with ``meta``) atomically; return their paths."""
    import json
    out_dir = pathlib.Path(out_dir)
    rows = build_rows(records, tasks, methods)
    paths = {}
    for ext, text in (("md", render_markdown(rows, methods, meta=meta)), ("csv", render_csv(rows, methods)),
                      ("tex", render_tex(rows, methods, meta=meta))):
        p = out_dir / f"{stem}.{ext}"
        atomic_write_text(p, text)
        paths[ext] = p
    if meta is not None:
        p = out_dir / f"{stem}.meta.json"
        atomic_write_text(p, json.dumps(meta, indent=1, sort_keys=True) + "\n")
        paths["meta"] = p
    return paths
