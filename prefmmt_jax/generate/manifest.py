"""Resumable builds: a manifest JSON records each finished piece with its recipe hash.

A piece is a named unit of work that writes some files (each atomically). It counts as done only
when the manifest lists it with the same recipe hash AND all its output files exist; then a rerun
skips it. The manifest entry is written after the outputs, so a build killed mid-piece redoes
that piece (its half-made outputs never exist under their final names: all writes are
tmp + ``os.replace``).

Each entry also stores the sha256 of every output file, and ``is_done`` verifies them: a file
changed or damaged after its build (a flipped byte, a truncated copy) is an error naming the file,
never data a run silently trains on. Entries written before checksums existed have none to check.
The manifest's read-merge-write holds ``data.lock.file_lock``, so concurrent builders on one cache
keep each other's entries.
"""
from __future__ import annotations

import json
import os
import time
from typing import Any, Callable, Dict, Iterable, List, Optional

from prefmmt_jax.data.content_hash import file_sha256
from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.data.lock import file_lock
from prefmmt_jax.errors import PrefMMTInputError

MANIFEST_NAME = "manifest.json"



class Manifest:
    def __init__(self, root: str):
        self.root = os.fspath(root)
        self.path = os.path.join(self.root, MANIFEST_NAME)
        self.pieces: Dict[str, Dict[str, Any]] = {}
        if os.path.exists(self.path):
            try:
                with open(self.path, "r", encoding="utf-8") as handle:
                    payload = json.load(handle)
                self.pieces = dict(payload["pieces"])
            except (OSError, ValueError, KeyError, TypeError) as err:
                raise PrefMMTInputError(f"unreadable build manifest ({err}); delete it to rebuild",
                                        file=self.path, field="pieces") from err
        self.ran: List[str] = []       # pieces this process (re)built
        self.skipped: List[str] = []   # pieces found finished

    def _abs(self, rel: str) -> str:
        return os.path.join(self.root, rel)

    def is_done(self, name: str, recipe_hash: str) -> bool:
        entry = self.pieces.get(name)
        if not entry or entry.get("hash") != recipe_hash:
            return False
        if not all(os.path.exists(self._abs(p)) for p in entry.get("outputs", [])):
            return False
        self.verify(name)
        return True

    def verify(self, name: str) -> None:
        """Check the outputs of piece `name` against the sha256 recorded when it was built."""
        for rel, want in sorted(self.pieces.get(name, {}).get("sha256", {}).items()):
            path = self._abs(rel)
            if os.path.isfile(path) and file_sha256(path) != want:
                raise PrefMMTInputError(
                    f"the file changed since piece {name!r} built it (sha256 differs from the build "
                    "manifest): damaged or edited. Delete it and rerun to rebuild it", file=path,
                    field="sha256", expected=f"sha256 {want[:16]}... as recorded in {self.path}")

    def record(self, name: str, recipe_hash: str, outputs: Iterable[str], info: Optional[Dict] = None):
        rel = [os.path.relpath(os.fspath(p), self.root) if os.path.isabs(os.fspath(p)) else os.fspath(p)
               for p in outputs]
        missing = [p for p in rel if not os.path.exists(self._abs(p))]
        if missing:
            raise PrefMMTInputError(f"piece {name!r} did not write {missing}", file=self.root,
                                    field=name, expected="every declared output to exist")
        sums = {p: file_sha256(self._abs(p)) for p in rel if os.path.isfile(self._abs(p))}
        self.pieces[name] = {"hash": recipe_hash, "outputs": rel, "sha256": sums, "finished": time.time(),
                             "info": info or {}}
        self.save(only=[name])

    def _read_disk(self) -> Dict[str, Dict[str, Any]]:
        if not os.path.exists(self.path):
            return {}
        with open(self.path, "r", encoding="utf-8") as handle:
            return dict(json.load(handle)["pieces"])

    def refresh(self) -> None:
        """Take in what other builders recorded since this object read the file."""
        with file_lock(self.path):
            self.pieces.update(self._read_disk())

    def save(self, only: Optional[List[str]] = None):
        """Write the manifest. With ``only``, merge just those entries into what is on disk, so
        two Manifest objects on one root (e.g. the AntMaze builder's) never drop each other's."""
        with file_lock(self.path):
            if only is not None:
                merged = self._read_disk()
                merged.update({k: self.pieces[k] for k in only})
                self.pieces = {**merged, **{k: v for k, v in self.pieces.items() if k not in merged}}
            payload = {"format": "prefmmt_build_manifest", "version": 1, "pieces": self.pieces}
            atomic_write_bytes(self.path, (json.dumps(payload, indent=1, sort_keys=True) + "\n").encode())

    def info(self, name: str) -> Dict[str, Any]:
        return dict(self.pieces.get(name, {}).get("info", {}))

    def run(self, name: str, recipe_hash: str, outputs: Iterable[str],
            build: Callable[[], Optional[Dict]]) -> Dict[str, Any]:
        """Run ``build()`` unless the piece is done; ``build`` may return an info dict to record."""
        outputs = list(outputs)
        if self.is_done(name, recipe_hash):
            self.skipped.append(name)
            return self.info(name)
        start = time.time()
        info = build() or {}
        self.record(name, recipe_hash, outputs, {**info, "seconds": round(time.time() - start, 2)})
        self.ran.append(name)
        return info
