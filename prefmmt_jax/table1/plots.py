"""Learning curves per task (PNG, matplotlib Agg) from the eval history stored in the records."""
from __future__ import annotations

import io
import pathlib

import numpy as np

from prefmmt_jax.table1.config import METHODS, task_spec
from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.table1.records import ResultRecord


def curves(records: list[ResultRecord], task: str) -> dict:
    """method -> (steps, mean, std) over the seeds that share the same eval steps."""
    out = {}
    for m in METHODS:
        hist = [r.history for r in records if r.task == task and r.method == m and r.history]
        if not hist:
            continue
        steps = sorted(set.intersection(*[{s for s, _ in h} for h in hist]))
        if not steps:
            continue
        vals = np.array([[dict(h)[s] for s in steps] for h in hist], dtype=float)
        out[m] = (np.array(steps), vals.mean(0), vals.std(0))
    return out


def plot_task(records, task, out_dir) -> pathlib.Path | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = curves(records, task)
    if not data:
        return None
    spec = task_spec(task)
    fig, ax = plt.subplots(figsize=(6, 4))
    for m, (steps, mean, std) in data.items():
        (line,) = ax.plot(steps, mean, label=m, lw=2 if m == "PrefMMT" else 1.2,
                          ls="--" if m == "IQL" else "-", marker="o", ms=3)
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.15)
    ax.set_title(spec.title)
    ax.set_xlabel("updates")
    ax.set_ylabel("success rate (%)" if spec.domain == "metaworld" else "normalised score")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    path = pathlib.Path(out_dir) / f"curves_{task}.png"
    atomic_write_bytes(path, buf.getvalue())
    return path


def plot_all(records, tasks, out_dir) -> list[pathlib.Path]:
    return [p for p in (plot_task(records, t, out_dir) for t in tasks) if p is not None]
