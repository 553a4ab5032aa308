"""Result records of Table 1: one JSON object per finished (task, method, seed) run.

The store is a JSONL file rewritten whole on every append (tmp file + fsync + ``os.replace``),
so a killed sweep never leaves a half-written record.  The read-modify-rewrite holds an exclusive
lock (``data.lock.file_lock``), so several sweeps sharing one results folder keep every record.
Reading still tolerates a torn *last* line (a file appended to by other tools) and rejects damage
anywhere else with the line number.  A record's score and history must be finite numbers: a
diverged run is an error, never a cell of the table.

Records are stored by (task, method, seed, preset), the id of their settings fingerprint
(``settings_id``) *and* the content hash of the data they read (``data_key``): a rerun under other
settings (``--iql_updates 500`` after 1,000) or on rebuilt data that came out different adds its
records beside the old ones, never over them. What a run read is the task's D4RL arrays
(``raw_hash``) and, for a method that learns from preferences, the labels it trained on
(``labels_hash``): IQL on the task reward reads no labels, so a change of teacher leaves its
records standing. Records written before these two hashes existed carry only ``data_hash`` (the
arrays and every teacher's labels) and are matched by it until a run on the same data adopts them
(``ResultStore.adopt``). The renderers take the records of one setting (``of_settings``) on one
dataset per task (``of_latest_data``) and refuse a mixture (``require_one_setting``).
"""
from __future__ import annotations

import collections
import hashlib
import json
import math
import pathlib
import warnings
from dataclasses import asdict, dataclass, field, replace

from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.data.lock import file_lock
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.finite import DivergenceError
from prefmmt_jax.jsonutil import to_json_safe

RECORD_VERSION = 1
_REQUIRED = ("task", "method", "seed", "preset", "score", "history")


@dataclass(frozen=True)
class RunResult:
    """What a learner returns for one run: the final score and the eval history."""
    score: float                                 # last evaluation: normalised score or success %
    history: tuple[tuple[int, float], ...]       # (update step, score) at every evaluation
    extra: dict = field(default_factory=dict)    # e.g. raw returns, success, losses


@dataclass(frozen=True)
class ResultRecord:
    task: str
    method: str
    seed: int
    preset: str
    source: str                                  # "generated" | "pt_d4rl"
    score: float
    history: tuple[tuple[int, float], ...]
    fingerprint: dict = field(default_factory=dict)
    wall_s: float = 0.0
    extra: dict = field(default_factory=dict)
    version: int = RECORD_VERSION
    data_hash: str | None = None                 # content hash of the dataset + every teacher's labels
    provenance: dict = field(default_factory=dict)  # package version, commit, libraries, device, time
    raw_hash: str | None = None                  # content hash of the D4RL arrays the run read
    labels_hash: str | None = None               # content hash of the labels it trained on (None: none)

    @property
    def key(self) -> tuple[str, str, int, str]:
        return (self.task, self.method, int(self.seed), self.preset)

    @property
    def settings(self) -> str:
        """The id of the settings the run was made under (`settings_id` of its fingerprint)."""
        return settings_id(self.fingerprint)

    @property
    def run_key(self) -> tuple[str, str, int, str, str]:
        """The run and its settings (what `pending_runs` asks for)."""
        return self.key + (self.settings,)

    @property
    def data_key(self) -> tuple[str, ...]:
        """The data the run read: ("raw", arrays' hash, labels' hash or "") or, for a record made
        before those hashes, ("all", the hash of the arrays and every teacher's labels)."""
        if self.raw_hash:
            return ("raw", self.raw_hash, self.labels_hash or "")
        return ("all", self.data_hash or "")

    @property
    def trained_labels(self) -> str | None:
        """The hash of the labels the run trained on; None for a run that read no labels (and for a
        record made before the split, whose ``data_hash`` covers its labels already)."""
        return self.labels_hash if self.raw_hash and self.labels_hash else None

    @property
    def dataset(self) -> str:
        """The hash naming the task's dataset the run was on (legacy records: ``data_hash``)."""
        return self.raw_hash or self.data_hash or ""

    @property
    def store_key(self) -> tuple:
        """What one record of the store stands for: the run, its settings and its data."""
        return self.run_key + self.data_key

    def to_json(self) -> str:
        d = asdict(self)
        d["history"] = [[int(s), float(v)] for s, v in self.history]
        return json.dumps(d, sort_keys=True, allow_nan=True)

    @classmethod
    def from_dict(cls, d: dict, *, file=None, line=None) -> "ResultRecord":
        missing = [k for k in _REQUIRED if k not in d]
        if missing:
            raise PrefMMTInputError(f"line {line}: record lacks {missing}", file=file, field=missing[0],
                                    expected="a Table 1 result record")
        d = _current_names(d)
        try:
            history = tuple((int(s), float(v)) for s, v in d["history"])
            return cls(task=str(d["task"]), method=str(d["method"]), seed=int(d["seed"]),
                       preset=str(d["preset"]), source=str(d.get("source", "generated")),
                       score=float(d["score"]), history=history,
                       fingerprint=dict(d.get("fingerprint", {})), wall_s=float(d.get("wall_s", 0.0)),
                       extra=dict(d.get("extra", {})), version=int(d.get("version", RECORD_VERSION)),
                       data_hash=d.get("data_hash"), provenance=dict(d.get("provenance", {})),
                       raw_hash=d.get("raw_hash"), labels_hash=d.get("labels_hash"))
        except (TypeError, ValueError) as err:
            raise PrefMMTInputError(f"line {line}: bad record ({err})", file=file, field="history/score",
                                    expected="numbers") from err


# Table 1's protocol preset was called "full" before it took the name of the data it reads ("paper")
LEGACY_PRESETS = {"full": "paper"}


def _current_names(d: dict) -> dict:
    """A stored record under today's names (its settings id follows, being made from them)."""
    if d.get("preset") not in LEGACY_PRESETS:
        return d
    new = LEGACY_PRESETS[d["preset"]]
    fp = dict(d.get("fingerprint") or {})
    if fp.get("preset") == d["preset"]:
        fp["preset"] = new
    return {**d, "preset": new, "fingerprint": fp}


def settings_id(fingerprint: dict | None) -> str:
    """A short hash of a settings fingerprint in its JSON form (tuples as lists), so a fingerprint
    read back from the store and one made by the config give the same id."""
    canonical = json.dumps(to_json_safe(dict(fingerprint or {})), sort_keys=True, allow_nan=False)
    return hashlib.sha1(canonical.encode()).hexdigest()[:12]


def of_settings(records, preset: str, fingerprint_of) -> list[ResultRecord]:
    """The records of ``preset`` made under the settings ``fingerprint_of(task)`` (dict or callable)."""
    lookup = fingerprint_of if callable(fingerprint_of) else fingerprint_of.__getitem__
    wanted: dict[str, str] = {}
    out = []
    for r in records:
        if r.preset != preset:
            continue
        if r.task not in wanted:
            wanted[r.task] = settings_id(lookup(r.task))
        if r.settings == wanted[r.task]:
            out.append(r)
    return out


def of_latest_data(records) -> tuple[list[ResultRecord], dict[str, dict]]:
    """One dataset per task: the records on the dataset of the task's last record (in store order,
    the one written last) and, of those that learn from labels, on the labels of its last such
    record, so a row never mixes runs on two datasets or two sets of labels. Returns
    ``(kept, set_aside)``; ``set_aside[task] = {"data_hash": kept dataset, "other": {what: count}}``
    for each task that had records on other data (``what``: the other dataset's hash, or
    ``"labels <hash>"`` for other labels of the same dataset)."""
    records = list(records)
    latest = {r.task: r.dataset for r in records}
    latest_labels = {r.task: r.trained_labels for r in records
                     if r.trained_labels is not None and r.dataset == latest[r.task]}
    kept: list[ResultRecord] = []
    set_aside: dict[str, dict] = {}
    for r in records:
        if r.dataset != latest[r.task]:
            what = r.dataset
        elif r.trained_labels is not None and r.trained_labels != latest_labels[r.task]:
            what = f"labels {r.trained_labels[:12]}"
        else:
            kept.append(r)
            continue
        other = set_aside.setdefault(r.task, {"data_hash": latest[r.task], "other": {}})["other"]
        other[what] = other.get(what, 0) + 1
    return kept, set_aside


def current_records(records, cfg, log=print) -> list[ResultRecord]:
    """The records a table of ``cfg`` (a `Table1Config`) shows: its settings, one dataset per task (its latest build);
    says what was set aside."""
    records = list(records)
    matching = of_settings(records, cfg.preset, cfg.fingerprint)
    other = collections.Counter(r.task for r in records if r.preset == cfg.preset)
    other.subtract(r.task for r in matching)
    for task, n in other.items():
        if n:
            log(f"[{task}] not shown: {n} runs made under other settings than this table's")
    kept, set_aside = of_latest_data(matching)
    for task, info in set_aside.items():
        other = ", ".join(f"{n} on {str(h)[:12]}" for h, n in info["other"].items())
        log(f"[{task}] the table shows the runs on data {str(info['data_hash'])[:12]}; set aside: {other}")
    return kept


def require_one_setting(records) -> None:
    """A table is of one setting: two records of one (task, method, seed, preset) are a mixture of
    settings (select them with `of_settings`), which would count one seed twice."""
    seen: dict[tuple, str] = {}
    for r in records:
        if r.key in seen and seen[r.key] != r.settings:
            raise PrefMMTInputError(f"records of {r.task} / {r.method} / seed {r.seed} under two settings "
                                    f"({seen[r.key]} and {r.settings}) given to one table", field="fingerprint",
                                    expected="the records of one setting (records.of_settings)")
        seen[r.key] = r.settings


def check_finite_scores(result: RunResult, what: str) -> None:
    """A NaN / inf score or history entry is a diverged run: raise naming the run and the step."""
    if not math.isfinite(float(result.score)):
        raise DivergenceError(f"{what}: the final score is {float(result.score)} (the run diverged or its "
                              "evaluation failed); no record is written", field="score",
                              expected="a finite score")
    for step, value in result.history:
        if not math.isfinite(float(value)):
            raise DivergenceError(f"{what}: the score at update {int(step)} is {float(value)} (the run "
                                  "diverged); no record is written", field="history",
                                  expected="finite scores at every evaluation")


def make_record(task, method, seed, preset, source, result: RunResult, fingerprint=None,
                wall_s=0.0, data_hash=None, provenance=None, raw_hash=None, labels_hash=None) -> ResultRecord:
    """The record of one finished run; a non-finite score or history entry raises instead."""
    check_finite_scores(result, f"{task} / {method} / seed {int(seed)}")
    return ResultRecord(task=task, method=method, seed=int(seed), preset=preset, source=source,
                        score=float(result.score),
                        history=tuple((int(s), float(v)) for s, v in result.history),
                        fingerprint=to_json_safe(dict(fingerprint or {})), wall_s=float(wall_s),
                        extra=to_json_safe(dict(result.extra)), data_hash=data_hash,
                        provenance=to_json_safe(dict(provenance or {})), raw_hash=raw_hash,
                        labels_hash=labels_hash)


def atomic_write_text(path: pathlib.Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


class ResultStore:
    """``results/table1.jsonl``: read, look up, and atomically add records."""

    def __init__(self, path):
        self.path = pathlib.Path(path)

    def read(self) -> list[ResultRecord]:
        if not self.path.exists():
            return []
        lines = self.path.read_text().splitlines()
        records = []
        for i, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                d = json.loads(line)
            except json.JSONDecodeError as err:
                if i == len(lines):
                    warnings.warn(f"{self.path}: ignoring a torn last line ({err})")
                    continue
                raise PrefMMTInputError(f"line {i} is not JSON ({err})", file=str(self.path),
                                        field=f"line {i}", expected="one JSON record per line") from err
            record = ResultRecord.from_dict(d, file=str(self.path), line=i)
            if not math.isfinite(record.score):  # written before scores were checked: redo that run
                warnings.warn(f"{self.path}: line {i} has score {record.score}; treating {record.key} as not done")
                continue
            records.append(record)
        return records

    def by_key(self) -> dict:
        """{store_key: record}: (task, method, seed, preset, settings id, data key...)."""
        return {r.store_key: r for r in self.read()}

    def is_done(self, task, method, seed, preset, fingerprint=None) -> bool:
        """A record of the run exists (under the settings ``fingerprint``, when given)."""
        key = (task, method, int(seed), preset)
        wanted = None if fingerprint is None else settings_id(fingerprint)
        return any(r.key == key and (wanted is None or r.settings == wanted) for r in self.read())

    def add(self, record: ResultRecord) -> None:
        """Add (or replace the record of the same run, settings and data) and rewrite the file
        atomically, under the lock; records of the run under other settings or data stay."""
        with file_lock(self.path):  # other sweeps may add to the same file at the same time
            kept = [r for r in self.read() if r.store_key != record.store_key]
            kept.append(record)
            atomic_write_text(self.path, "".join(r.to_json() + "\n" for r in kept))

    def adopt(self, task: str, data_hash: str, raw_hash: str, labels_hash_of) -> int:
        """Give the records of ``task`` made before records carried ``raw_hash`` / ``labels_hash``,
        and made on this very data (their ``data_hash`` is ``data_hash``), the two hashes:
        ``labels_hash_of(method)`` is the labels' hash for a method that trains on them, else None.
        Rewrites the file atomically under the lock (an adopted record that is now the same run,
        settings and data as a later record gives way to it, as `add` would); returns how many
        records were adopted."""
        with file_lock(self.path):
            records = self.read()
            adopted = 0
            out = []
            for r in records:
                if r.task == task and not r.raw_hash and r.data_hash and r.data_hash == data_hash:
                    r = replace(r, raw_hash=raw_hash, labels_hash=labels_hash_of(r.method))
                    adopted += 1
                out.append(r)
            if adopted:
                last = {r.store_key: i for i, r in enumerate(out)}
                out = [r for i, r in enumerate(out) if last[r.store_key] == i]
                atomic_write_text(self.path, "".join(r.to_json() + "\n" for r in out))
        return adopted
