"""Table 1 from result records: mean +- std over seeds per cell, domain averages, the paper beside.

Cells read "ours (paper)", e.g. ``84.40 ± 2.45 (84.40 ± 2.45)``.  A domain average is computed as
in the paper: mean of the task means and mean of the task stds, over the tasks of that domain
that have results (the paper's number beside it is its own average row for a full domain, else
the same average of the paper's cells of the selected tasks).  The best preference-learning method of each row (the oracle IQL excluded) is
bold (tied best: all bold; a row where every method ties: none).  Std over seeds is the population std (ddof 0); one seed gives std 0.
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


@dataclass(frozen=True)
class Cell:
    mean: float
    std: float
    n: int          # seeds (task rows) or tasks (average rows)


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
    if not contenders:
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
                    cells[m] = Cell(float(np.mean(scores)), float(np.std(scores)), len(scores))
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
                                    float(np.mean([c.std for c in have])), len(have))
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
        rows.append(Row(domain, DOMAIN_TITLES[domain], domain, True, avg_cells, paper_avg, "",
                        _best(avg_cells)))
    return rows


def _fmt(mean_std) -> str:
    if mean_std is None:
        return "–"
    mean, std = mean_std
    return f"{mean:.2f} ± {std:.2f}"


def _cell_text(row: Row, m: str) -> tuple[str, str]:
    ours = row.cells.get(m)
    ours_s = _fmt((ours.mean, ours.std)) if ours else "–"
    paper_s = _fmt(row.paper.get(m)) if m in row.paper else "–"
    return ours_s, paper_s


def _source_line(rows: list[Row]) -> str:
    parts = []
    for r in rows:
        if r.is_average:
            continue
        label = {"generated": "generated (this project's data and labels)",
                 "pt_d4rl": "D4RL + PT human labels"}.get(r.source, r.source)
        parts.append(f"{r.name}: {label}")
    return "Data source per task — " + "; ".join(parts) + "."


def render_markdown(rows: list[Row], methods=METHODS, title="Table 1 (ours vs paper)") -> str:
    methods = tuple(m for m in METHODS if m in methods)
    head = ["task", "source"] + [("IQL (task reward)" if m == ORACLE else m) for m in methods]
    out = [f"# {title}", "",
           "Each cell: **ours** mean ± std over seeds, then (paper mean ± std, 5 runs, 100 human queries). "
           "D4RL rows: normalised score; MetaWorld rows: success rate (%). "
           "Bold: best preference-learning method of the row by our mean (oracle IQL excluded).", "",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = []
        for m in methods:
            ours, paper = _cell_text(r, m)
            if m in r.best:
                ours = f"**{ours}**"
            cells.append(f"{ours} ({paper})")
        name = f"**{r.title}**" if r.is_average else r.name
        out.append("| " + " | ".join([name, r.source if not r.is_average else ""] + cells) + " |")
    out += ["", _source_line(rows), ""]
    seeds = sorted({c.n for r in rows if not r.is_average for c in r.cells.values()})
    if seeds:
        out.append(f"Seeds per cell: {', '.join(map(str, seeds))}.")
    return "\n".join(out) + "\n"


def render_csv(rows: list[Row], methods=METHODS) -> str:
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


def render_tex(rows: list[Row], methods=METHODS) -> str:
    methods = tuple(m for m in METHODS if m in methods)
    cols = "l" + "c" * len(methods)
    head = " & ".join(["Task"] + [("IQL (task reward)" if m == ORACLE else m) for m in methods])
    out = [r"% Table 1: ours (paper). Bold: best preference method per row (oracle excluded).",
           r"\begin{tabular}{" + cols + "}", r"\toprule", head + r" \\", r"\midrule"]
    for r in rows:
        cells = []
        for m in methods:
            c = r.cells.get(m)
            ours = f"{c.mean:.2f} $\\pm$ {c.std:.2f}" if c else "--"
            if m in r.best:
                ours = r"\textbf{" + ours + "}"
            p = r.paper.get(m)
            paper = f" ({p[0]:.2f} $\\pm$ {p[1]:.2f})" if p else ""
            cells.append(ours + paper)
        name = _tex_escape(r.title if r.is_average else r.name)
        if r.is_average:
            name = r"\textbf{" + name + "}"
        out.append(" & ".join([name] + cells) + r" \\")
        if r.is_average:
            out.append(r"\midrule")
    out += [r"\bottomrule", r"\end{tabular}",
            "% " + _source_line(rows)]
    return "\n".join(out) + "\n"


def render_summary(rows: list[Row], methods=METHODS) -> str:
    """A compact fixed-width table for the terminal (ours only, paper in brackets)."""
    methods = tuple(m for m in METHODS if m in methods)
    names = [r.title if r.is_average else r.name for r in rows]
    w0 = max([4] + [len(n) for n in names])
    lines = [" ".join([f"{'task':<{w0}}"] + [f"{m:>22}" for m in methods])]
    for r, n in zip(rows, names):
        cells = []
        for m in methods:
            c = r.cells.get(m)
            p = r.paper.get(m)
            mark = "*" if m in r.best else ""
            s = (f"{mark}{c.mean:.1f}±{c.std:4.1f}" if c else "–") + (f" ({p[0]:5.1f})" if p else "        ")
            cells.append(f"{s:>22}")   # the marker sits on its own number, never in the gap
        lines.append(" ".join([f"{n:<{w0}}"] + cells))
    lines.append("*score: best preference method of the row (ours); (paper mean)")
    return "\n".join(lines)


def write_tables(records, tasks, methods, out_dir, stem="table1") -> dict:
    """Write ``<stem>.md/.csv/.tex`` atomically; return their paths."""
    out_dir = pathlib.Path(out_dir)
    rows = build_rows(records, tasks, methods)
    paths = {}
    for ext, fn in (("md", render_markdown), ("csv", render_csv), ("tex", render_tex)):
        p = out_dir / f"{stem}.{ext}"
        atomic_write_text(p, fn(rows, methods))
        paths[ext] = p
    return paths
