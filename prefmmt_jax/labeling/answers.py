"""The answer log of a labelling folder: ``answers.jsonl``, append-only, one JSON object a line.

A line: ``{"seq", "annotator", "pair", "indices": [start_1, start_2], "answer", "time", "tab"}``.
``seq`` is the line's number (0-based); ``answer`` is ``left`` (segment 1 preferred), ``right``,
``equal`` or ``skip``. The latest line of an (annotator, pair) is that annotator's answer, so
going back and changing an answer appends a line and never duplicates a pair.

Writing takes a thread lock and an ``fcntl`` lock (several servers may share a folder), reads the
lines others appended since, checks that the writer saw the pair's current answer (two tabs: a
stale tab gets ``AnswerConflict`` instead of silently overwriting), appends, flushes and fsyncs;
only then is the answer acknowledged. A killed write can leave only a partial last line, which
was never acknowledged and is cut off when the log is next opened.
"""
from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import re
import threading
from typing import Dict, Iterator, Optional, Sequence, Tuple

from prefmmt_jax.errors import PrefMMTInputError

ANSWERS_NAME = "answers.jsonl"
LOCK_NAME = ".answers.lock"
ANSWER_CHOICES = ("left", "right", "equal", "skip")
ANSWER_TO_RAW = {"left": 0, "right": 1, "equal": -1}   # PT's raw labels; skip is not a label
ANNOTATOR_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.@-]{0,63}$")
NOT_SEEN = -1   # what a client sends as `seen` for a pair it saw unanswered


class AnswerConflict(Exception):
    """The pair's answer changed since the writer last saw it (another tab or server)."""

    def __init__(self, current: dict):
        super().__init__(f"pair {current['pair']} was answered {current['answer']!r} meanwhile "
                         f"(at {current['time']})")
        self.current = current


def check_annotator(annotator) -> str:
    if not isinstance(annotator, str) or not ANNOTATOR_PATTERN.match(annotator):
        raise PrefMMTInputError(f"annotator id {annotator!r}", field="annotator",
                                expected="1-64 characters of letters, digits, _ . @ -, starting with a letter or digit")
    return annotator


class AnswerLog:
    """``answers.jsonl`` of ``folder`` for the pairs ``(indices_1[i], indices_2[i])``."""

    def __init__(self, folder: str, indices_1: Sequence[int], indices_2: Sequence[int]):
        self.path = os.path.join(folder, ANSWERS_NAME)
        self.lock_path = os.path.join(folder, LOCK_NAME)
        self.pairs = [(int(a), int(b)) for a, b in zip(indices_1, indices_2)]
        self._thread_lock = threading.Lock()
        self._offset = 0
        self._n_lines = 0
        self._latest: Dict[Tuple[str, int], dict] = {}
        self._revisions: Dict[Tuple[str, int], int] = {}
        with self._locked():
            self._cut_partial_tail()
            self._read_new()

    # ------------------------------------------------------------------ locking and reading
    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        with self._thread_lock:
            with open(self.lock_path, "a+b") as lock:
                fcntl.flock(lock.fileno(), fcntl.LOCK_EX)
                try:
                    yield
                finally:
                    fcntl.flock(lock.fileno(), fcntl.LOCK_UN)

    def _cut_partial_tail(self) -> None:
        if not os.path.exists(self.path):
            return
        with open(self.path, "rb+") as handle:
            data = handle.read()
            if data and not data.endswith(b"\n"):
                keep = data.rfind(b"\n") + 1
                handle.truncate(keep)
                handle.flush()
                os.fsync(handle.fileno())

    def _read_new(self) -> None:
        if not os.path.exists(self.path):
            return
        with open(self.path, "rb") as handle:
            handle.seek(self._offset)
            data = handle.read()
        end = data.rfind(b"\n") + 1      # only complete lines; a line being written is read later
        for raw in data[:end].splitlines():
            self._n_lines += 1
            self._apply(self._parse(raw, self._n_lines))
        self._offset += end

    def _parse(self, raw: bytes, line_no: int) -> dict:
        where = f"{self.path}:{line_no}"
        try:
            rec = json.loads(raw)
        except ValueError as exc:
            raise PrefMMTInputError(f"line {line_no} is not JSON ({exc})", file=self.path,
                                    expected="one JSON answer a line") from exc
        if not isinstance(rec, dict) or rec.get("answer") not in ANSWER_CHOICES \
                or not isinstance(rec.get("pair"), int) or not isinstance(rec.get("annotator"), str):
            raise PrefMMTInputError(f"line {line_no} is not an answer: {raw[:120]!r}", file=self.path,
                                    field="answer", expected=f"annotator, pair, answer in {ANSWER_CHOICES}")
        pair = rec["pair"]
        if not 0 <= pair < len(self.pairs) or tuple(rec.get("indices", ())) != self.pairs[pair]:
            raise PrefMMTInputError(f"line {line_no} answers pair {pair} {rec.get('indices')}, which is not "
                                    "a pair of this folder", file=where, field="pair",
                                    expected=f"0..{len(self.pairs) - 1} with the folder's start indices")
        return rec

    def _apply(self, rec: dict) -> None:
        key = (rec["annotator"], rec["pair"])
        self._latest[key] = rec
        self._revisions[key] = self._revisions.get(key, 0) + 1

    # ------------------------------------------------------------------ the public view
    def check_pair(self, pair) -> int:
        if isinstance(pair, bool) or not isinstance(pair, int) or not 0 <= pair < len(self.pairs):
            raise PrefMMTInputError(f"pair {pair!r} does not exist", file=self.path, field="pair",
                                    expected=f"an integer in 0..{len(self.pairs) - 1} ({len(self.pairs)} pairs)")
        return pair

    def refresh(self) -> None:
        with self._locked():
            self._read_new()

    def answers(self, annotator: Optional[str] = None) -> Dict[str, Dict[int, dict]]:
        """{annotator: {pair: latest record}} (one annotator if given), after reading new lines."""
        self.refresh()
        with self._thread_lock:
            out: Dict[str, Dict[int, dict]] = {}
            for (who, pair), rec in sorted(self._latest.items()):
                if annotator is None or who == annotator:
                    out.setdefault(who, {})[pair] = dict(rec)
            return out

    def revisions(self) -> Dict[Tuple[str, int], int]:
        """How many lines each (annotator, pair) has (1 = answered once, never changed)."""
        self.refresh()
        with self._thread_lock:
            return dict(self._revisions)

    def record(self, annotator: str, pair: int, answer: str, seen: int, tab: str = "") -> Tuple[dict, bool]:
        """Append an answer; returns (the pair's record now, whether a line was written).

        ``seen`` is the ``seq`` of the answer the writer was shown for this pair (``NOT_SEEN``
        if it was unanswered). If the pair's answer is another one now, ``AnswerConflict``; the
        same answer again writes nothing."""
        check_annotator(annotator)
        self.check_pair(pair)
        if answer not in ANSWER_CHOICES:
            raise PrefMMTInputError(f"answer {answer!r}", field="answer", expected=f"one of {ANSWER_CHOICES}")
        if isinstance(seen, bool) or not isinstance(seen, int):
            raise PrefMMTInputError(f"seen {seen!r}", field="seen",
                                    expected=f"the seq of the answer shown, or {NOT_SEEN}")
        with self._locked():
            self._read_new()
            current = self._latest.get((annotator, pair))
            if current is not None and current["answer"] == answer:
                return dict(current), False
            if (current["seq"] if current is not None else NOT_SEEN) != seen:
                if current is None:   # the writer saw an answer that is not in the log
                    raise PrefMMTInputError(f"seen {seen} but pair {pair} has no answer", field="seen",
                                            expected=str(NOT_SEEN))
                raise AnswerConflict(dict(current))
            rec = {"seq": self._n_lines, "annotator": annotator, "pair": pair,
                   "indices": list(self.pairs[pair]), "answer": answer,
                   "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                   "tab": str(tab)[:64]}
            line = (json.dumps(rec, sort_keys=True) + "\n").encode("utf-8")
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                os.write(fd, line)
                os.fsync(fd)
            finally:
                os.close(fd)
            self._offset += len(line)
            self._n_lines += 1
            self._apply(rec)
            return dict(rec), True
