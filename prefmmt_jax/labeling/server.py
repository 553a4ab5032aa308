"""``prefmmt-label serve``: the local labelling page (stdlib ``http.server``).

Routes::

    GET  /                        the page (page.html)
    GET  /api/task                task, instruction, clip geometry, the pairs and their clip URLs
    GET  /api/answers?annotator=  that annotator's answers, how many remain, where to resume
    POST /api/answer              {annotator, pair, answer, seen, tab} -> saved (fsync) before the reply
    GET  /clips/<start>.jpg       a film strip

Bound to a loopback address (the default, 127.0.0.1), it answers only requests from a loopback
peer whose Host header names this machine (a web page elsewhere cannot drive it through DNS
rebinding); anything else gets 403 with the reason. Errors are JSON ``{"error": ...}``: 400 bad
input, 404 unknown pair or path, 409 the pair was answered meanwhile in another tab (with the
current answer; nothing is overwritten until the person confirms).
"""
from __future__ import annotations

import http.server
import ipaddress
import json
import os
import re
import socket
import socketserver
import threading
import urllib.parse
from importlib import resources
from typing import Optional

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.labeling.answers import NOT_SEEN, AnswerConflict, AnswerLog, check_annotator
from prefmmt_jax.labeling.prepare import CLIPS_DIR, clip_path, read_manifest
from prefmmt_jax.labeling.render import grid_shape

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
MAX_BODY = 4096
LOCAL_NAMES = {"localhost", "127.0.0.1", "::1"}
CLIP_ROUTE = re.compile(r"^/clips/(\d{1,12})\.jpg$")


def is_loopback(host: str) -> bool:
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def host_header_name(value: Optional[str]) -> str:
    """The host name of a Host header (``127.0.0.1:8765`` -> ``127.0.0.1``, ``[::1]:80`` -> ``::1``)."""
    value = (value or "").strip().lower()
    if value.startswith("["):
        return value[1:value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def local_request_refusal(bound_host: str, peer: str, host_header: Optional[str]) -> Optional[str]:
    """Why a request must be refused when the server is bound to a loopback address, else None."""
    if not is_loopback(bound_host):
        return None
    if not is_loopback(peer):
        return (f"this server is bound to {bound_host} and answers only this machine; the request came "
                f"from {peer} (serve with --host 0.0.0.0 to label from other machines)")
    name = host_header_name(host_header)
    if name not in LOCAL_NAMES and not is_loopback(name):
        return (f"Host header {host_header!r} does not name this machine; open the page as "
                f"http://127.0.0.1 or http://localhost")
    return None


def task_payload(manifest: dict) -> dict:
    render = manifest["render"]
    cols, rows = grid_shape(manifest["query_len"], render["columns"])
    pairs = [{"pair": i, "left": f"/{CLIPS_DIR}/{a}.jpg", "right": f"/{CLIPS_DIR}/{b}.jpg"}
             for i, (a, b) in enumerate(zip(manifest["indices_1"], manifest["indices_2"]))]
    return {"task": manifest["task"], "env_id": manifest["env_id"], "instruction": manifest["instruction"],
            "query_len": manifest["query_len"], "fps": manifest["fps"], "frame_size": render["size"],
            "columns": cols, "rows": rows, "n_pairs": len(pairs), "pairs": pairs}


def progress_payload(log: AnswerLog, annotator: str) -> dict:
    mine = log.answers(annotator).get(annotator, {})
    n = len(log.pairs)
    unanswered = [i for i in range(n) if i not in mine]
    return {"annotator": annotator,
            "answers": {str(p): {"answer": r["answer"], "seq": r["seq"], "time": r["time"]} for p, r in mine.items()},
            "answered": len(mine), "skipped": sum(r["answer"] == "skip" for r in mine.values()),
            "remaining": len(unanswered), "resume_at": unanswered[0] if unanswered else None, "n_pairs": n}


class LabelServer(socketserver.ThreadingMixIn, http.server.HTTPServer):
    """Serves one labelling folder; ``serve_forever()`` / ``shutdown()`` as any ``HTTPServer``."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, folder: str, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT):
        self.folder = folder
        self.manifest = read_manifest(folder)
        self.log = AnswerLog(folder, self.manifest["indices_1"], self.manifest["indices_2"])
        self.task = task_payload(self.manifest)
        missing = [s for s in sorted(set(self.manifest["indices_1"]) | set(self.manifest["indices_2"]))
                   if not os.path.isfile(clip_path(folder, s))]
        if missing:
            raise PrefMMTInputError(f"{len(missing)} clips are not rendered yet (first: start {missing[0]})",
                                    file=os.path.join(folder, CLIPS_DIR), field="clips",
                                    expected="rerun `prefmmt-label prepare` with the same arguments to finish")
        self.page = resources.files("prefmmt_jax.labeling").joinpath("page.html").read_bytes()
        self.starts = set(self.manifest["indices_1"]) | set(self.manifest["indices_2"])
        self.bound_host = host
        if ":" in host:
            self.address_family = socket.AF_INET6
        try:
            super().__init__((host, int(port)), _Handler)
        except OSError as exc:
            raise PrefMMTInputError(f"cannot listen on {host}:{port} ({exc.strerror or exc})", field="port",
                                    expected="a free port (or --port 0 for any free one)") from exc

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{'[' + host + ']' if ':' in host else host}:{port}/"

    def start_background(self) -> threading.Thread:
        thread = threading.Thread(target=self.serve_forever, name="prefmmt-label", daemon=True)
        thread.start()
        return thread


class _Handler(http.server.BaseHTTPRequestHandler):
    server: LabelServer
    protocol_version = "HTTP/1.1"

    def log_message(self, fmt, *args):  # quiet: the terminal shows the URL and errors only
        pass

    # ------------------------------------------------------------------ replies
    def _send(self, status: int, body: bytes, content_type: str, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, payload: dict) -> None:
        self._send(status, json.dumps(payload).encode("utf-8"), "application/json; charset=utf-8")

    def _refused(self) -> bool:
        reason = local_request_refusal(self.server.bound_host, self.client_address[0], self.headers.get("Host"))
        if reason:
            self._json(403, {"error": reason})
        return reason is not None

    # ------------------------------------------------------------------ routes
    def do_GET(self) -> None:
        if self._refused():
            return
        url = urllib.parse.urlsplit(self.path)
        try:
            if url.path in ("/", "/index.html"):
                self._send(200, self.server.page, "text/html; charset=utf-8")
            elif url.path == "/api/task":
                self._json(200, self.server.task)
            elif url.path == "/api/answers":
                query = urllib.parse.parse_qs(url.query)
                annotator = check_annotator((query.get("annotator") or [""])[0])
                self._json(200, progress_payload(self.server.log, annotator))
            elif CLIP_ROUTE.match(url.path):
                start = int(CLIP_ROUTE.match(url.path).group(1))
                path = clip_path(self.server.folder, start)
                if start not in self.server.starts or not os.path.isfile(path):
                    self._json(404, {"error": f"no clip for segment start {start}"})
                    return
                with open(path, "rb") as handle:
                    self._send(200, handle.read(), "image/jpeg", cache=True)
            else:
                self._json(404, {"error": f"no such page {url.path!r}"})
        except PrefMMTInputError as exc:
            self._json(400, {"error": str(exc)})

    do_HEAD = do_GET

    def do_POST(self) -> None:
        if self._refused():
            return
        if urllib.parse.urlsplit(self.path).path != "/api/answer":
            self._json(404, {"error": f"no such endpoint {self.path!r}"})
            return
        # JSON only: a form on another site cannot send this content type without a preflight
        if not (self.headers.get("Content-Type") or "").startswith("application/json"):
            self._json(415, {"error": "send the answer as application/json"})
            return
        length = int(self.headers.get("Content-Length") or 0)
        if not 0 < length <= MAX_BODY:
            self._json(400, {"error": f"body of {length} bytes (expected 1..{MAX_BODY})"})
            return
        try:
            body = json.loads(self.rfile.read(length))
            if not isinstance(body, dict):
                raise ValueError("not an object")
        except ValueError as exc:
            self._json(400, {"error": f"the body is not a JSON object ({exc})"})
            return
        log = self.server.log
        try:
            annotator = check_annotator(body.get("annotator"))
            pair = body.get("pair")
            if isinstance(pair, bool) or not isinstance(pair, int) or not 0 <= pair < len(log.pairs):
                self._json(404, {"error": f"pair {pair!r} does not exist; this folder has {len(log.pairs)} "
                                          f"pairs (0..{len(log.pairs) - 1})"})
                return
            record, written = log.record(annotator, pair, body.get("answer"), body.get("seen", NOT_SEEN),
                                         tab=body.get("tab", ""))
        except AnswerConflict as exc:
            current = exc.current
            self._json(409, {"error": f"pair {pair} was answered '{current['answer']}' in another tab or window "
                                      f"at {current['time']}; yours was not saved",
                             "current": {"answer": current["answer"], "seq": current["seq"],
                                         "time": current["time"]}})
            return
        except PrefMMTInputError as exc:
            self._json(400, {"error": str(exc)})
            return
        progress = progress_payload(log, annotator)
        self._json(200, {"saved": written, "record": {"pair": record["pair"], "answer": record["answer"],
                                                      "seq": record["seq"], "time": record["time"]},
                         "remaining": progress["remaining"], "answered": progress["answered"],
                         "resume_at": progress["resume_at"]})


def serve(folder: str, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, announce=print) -> None:
    """Serve until interrupted (Ctrl-C); every answer is already on disk when it is acknowledged."""
    server = LabelServer(folder, host, port)
    announce(f"prefmmt-label: labelling {server.manifest['task']} ({server.task['n_pairs']} pairs) at {server.url}"
             "  (Ctrl-C to stop; answers are saved as they are given)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
