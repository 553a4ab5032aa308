"""Download PT's real human labels: `prefmmt-fetch-labels --out DIR [--url URL]`
(`python -m prefmmt_jax.labels_fetch`, `make fetch-labels`).

Fetches the Preference Transformer repository tarball (MIT), takes ONLY the data files under
`human_label/<task>/` (`indices_num*`, `indices_2_num*`, `label_human`), checks that every task
has exactly those three and that they parse (restricted unpickler: numpy arrays and int lists
only, nothing can execute), and moves each task folder into DIR atomically. Nothing from the
tarball is extracted by `tarfile` itself: member bytes are read and written by us under names
we validated, so absolute paths, '..', links and devices cannot escape DIR.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
import tarfile
import tempfile
import urllib.error
import urllib.request

from prefmmt_jax import cli_common as cli
from prefmmt_jax.data.atomic import atomic_write_bytes, replace_dir
from prefmmt_jax.data.labels import load_pt_labels
from prefmmt_jax.errors import PrefMMTInputError

PT_COMMIT = "f71647bb075c8287e2f26aded78aa8f1ac176eb5"
DEFAULT_URL = f"https://github.com/csmile-1006/PreferenceTransformer/archive/{PT_COMMIT}.tar.gz"
DATA_FILE = re.compile(r"^(indices_2_num\d+(_q\d+)?|indices_num\d+(_q\d+)?|label_human)$")
TASK_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
MAX_FILE_BYTES = 16 * 1024 * 1024  # the real files are a few kB; refuse anything huge


class FetchError(RuntimeError):
    """A download or archive problem, reported as one clear line."""


def download(url: str, dest: str, timeout: float) -> str:
    """Stream `url` into `dest`; return its sha256."""
    digest = hashlib.sha256()
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response, open(dest, "wb") as out:
            while True:
                chunk = response.read(1 << 20)
                if not chunk:
                    break
                digest.update(chunk)
                out.write(chunk)
    except (urllib.error.URLError, OSError, ValueError) as exc:
        reason = getattr(exc, "reason", exc)
        raise FetchError(
            f"cannot download {url} ({reason}). No network? Download PT's repository tarball on a "
            f"machine with internet ({DEFAULT_URL}) and pass --url file:///path/to/it.tar.gz") from exc
    return digest.hexdigest()


def _safe_parts(name: str) -> list[str] | None:
    """Path components of a member name, or None if it is absolute or climbs out ('..')."""
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name) or "\\" in name:
        return None
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if any(p == ".." for p in parts):
        return None
    return parts


def select_label_members(archive: tarfile.TarFile) -> tuple[dict[str, dict[str, tarfile.TarInfo]], list[str]]:
    """Map task -> {file name -> member} for `[<top>/]human_label/<task>/<data file>`; plus skipped names."""
    tasks: dict[str, dict[str, tarfile.TarInfo]] = {}
    skipped: list[str] = []
    for member in archive.getmembers():
        parts = _safe_parts(member.name)
        if parts is None:
            skipped.append(f"{member.name} (unsafe path)")
            continue
        if "human_label" not in parts:
            continue
        at = parts.index("human_label")
        rest = parts[at + 1:]
        if at > 1 or len(rest) != 2:
            if len(rest) > 0 and not member.isdir():
                skipped.append(f"{member.name} (not a task data file)")
            continue
        task, fname = rest
        if not member.isfile():
            if not member.isdir():
                skipped.append(f"{member.name} (not a regular file)")
            continue
        if not TASK_NAME.match(task) or not DATA_FILE.match(fname):
            skipped.append(f"{member.name} (not a label data file)")
            continue
        if member.size > MAX_FILE_BYTES:
            raise FetchError(f"{member.name} is {member.size} bytes; label files are a few kB")
        tasks.setdefault(task, {})[fname] = member
    return tasks, skipped


def _check_trio(task: str, names: list[str]) -> None:
    kinds = {"indices_2": [n for n in names if n.startswith("indices_2_num")],
             "indices_1": [n for n in names if n.startswith("indices_num")],
             "labels": [n for n in names if n == "label_human"]}
    wrong = {k: v for k, v in kinds.items() if len(v) != 1}
    if wrong or len(names) != 3:
        raise FetchError(f"task {task}: expected exactly indices_num*, indices_2_num*, label_human; "
                         f"found {sorted(names)}")


def fetch(url: str, out: str, tasks: list[str] | None = None, timeout: float = 60.0) -> dict:
    """Download, filter, verify and install the label folders; returns a summary dict."""
    out = os.path.abspath(out)
    os.makedirs(out, exist_ok=True)
    staging = tempfile.mkdtemp(dir=out, prefix=".fetch-", suffix=".tmp")
    try:
        tarball = os.path.join(staging, "repo.tar")
        sha256 = download(url, tarball, timeout)
        try:
            with tarfile.open(tarball, "r:*") as archive:
                found, skipped = select_label_members(archive)
                if not found:
                    raise FetchError(f"{url} has no human_label/<task>/ data files")
                wanted = sorted(found) if not tasks else tasks
                missing = [t for t in wanted if t not in found]
                if missing:
                    raise FetchError(f"tasks {missing} are not in the archive; it has {sorted(found)}")
                files = {}
                for task in wanted:
                    _check_trio(task, list(found[task]))
                    task_dir = os.path.join(staging, "tasks", task)
                    os.makedirs(task_dir)
                    for fname, member in sorted(found[task].items()):
                        handle = archive.extractfile(member)
                        payload = handle.read(MAX_FILE_BYTES + 1) if handle else b""
                        atomic_write_bytes(os.path.join(task_dir, fname), payload)
                        files[f"{task}/{fname}"] = hashlib.md5(payload).hexdigest()
        except tarfile.TarError as exc:
            raise FetchError(f"{url} is not a readable tar archive ({exc})") from exc
        counts = {}
        for task in wanted:  # parse check: the restricted unpickler cannot execute anything
            try:
                labels = load_pt_labels(os.path.join(staging, "tasks", task), trust_pickle=True)
            except PrefMMTInputError as exc:
                raise FetchError(f"task {task}: {exc}") from exc
            counts[task] = len(labels)
        for task in wanted:
            replace_dir(os.path.join(staging, "tasks", task), os.path.join(out, task))
        summary = {"url": url, "sha256": sha256, "pt_commit_default": PT_COMMIT, "tasks": counts,
                   "md5": files, "skipped": skipped}
        atomic_write_bytes(os.path.join(out, "FETCHED.json"),
                           (json.dumps(summary, indent=1, sort_keys=True) + "\n").encode())
        return summary
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def build_parser() -> cli.Parser:
    parser = cli.Parser("prefmmt-fetch-labels", description=__doc__)
    parser.add_argument("--url", default=DEFAULT_URL, help="PT repository tarball (http(s):// or file://)")
    parser.add_argument("--out", required=True, help="folder that receives one sub-folder per task")
    parser.add_argument("--tasks", **cli.list_arg(str, "task"), default=None, help="only these tasks; None: all")
    parser.add_argument("--timeout", type=float, default=60.0, help="network timeout in seconds")
    return parser


def run(args) -> int:
    summary = fetch(args.url, args.out, list(args.tasks) if args.tasks else None, args.timeout)
    for task, n in sorted(summary["tasks"].items()):
        print(f"{task}: {n} labels")
    print(f"wrote {len(summary['tasks'])} task folders to {os.path.abspath(args.out)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return cli.run_main(build_parser(), run, argv, input_errors=(FetchError,))


if __name__ == "__main__":
    sys.exit(main())
