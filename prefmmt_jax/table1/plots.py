"""Learning curves per task (PNG, matplotlib Agg) from the eval history stored in the records: the preset
and task in the title, the legend outside the axes, one marker and dash per method."""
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


# one style per method: a distinct marker and dash, and widths that shrink down the list, so curves
# that coincide stay visible (the wider one shows around the narrower one drawn on top)
_STYLE = {m: (mk, ls) for m, mk, ls in zip(METHODS, ("o", "s", "^", "D", "v", "P", "X", "*"),
                                             ("--", "-", "-.", ":", "-", "--", "-.", "-"))}


def plot_task(records, task, out_dir, meta: dict | None = None) -> pathlib.Path | None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = curves(records, task)
    if not data:
        return None
    spec = task_spec(task)
    preset = (meta or {}).get("preset")
    fig, ax = plt.subplots(figsize=(7.5, 4))
    n = len(data)
    for k, (m, (steps, mean, std)) in enumerate(data.items()):
        marker, dash = _STYLE.get(m, ("o", "-"))
        width = 1.0 + 2.2 * (n - 1 - k) / max(n - 1, 1)
        seeds = len([r for r in records if r.task == task and r.method == m and r.history])
        (line,) = ax.plot(steps, mean, label=f"{m} (n={seeds})", lw=width, ls=dash, marker=marker,
                          ms=8 if len(steps) == 1 else 4 + width, zorder=2 + k, alpha=0.9)
        if seeds > 1:
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.12, zorder=1)
    title = spec.title + (f" (preset {preset}" + (": smoke test, not comparable to the paper)" if preset == "quick"
                                                  else ")") if preset else "")
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("updates")
    ax.set_ylabel("success rate (%)" if spec.domain == "metaworld" else "normalised score")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    path = pathlib.Path(out_dir) / f"curves_{task}.png"
    atomic_write_bytes(path, buf.getvalue())
    return path


def plot_all(records, tasks, out_dir, meta: dict | None = None) -> list[pathlib.Path]:
    return [p for p in (plot_task(records, t, out_dir, meta) for t in tasks) if p is not None]
