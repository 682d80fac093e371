"""The labelling web page: stdlib http.server in a thread, static files in web/, a small JSON API.

Pages and endpoints (all JSON unless noted; errors are ``{"error": text}`` with status 400 or 404):

    GET  /                               the page (web/index.html, app.js, app.css under /static/)
    GET  /api/meta                       {classes, tau, videos, n_proposals, feature_model, last_gp_model}
    GET  /api/items?video=&filter=&label=&order=&offset=&limit=
                                         proposal summaries (core.Labeler.list_items): filter all | unlabelled
                                         | labelled | manual | gp | uncertain, order ingest | suggest
    GET  /api/thumb/<row id>/rgb.png     RGB crop (PNG);  /depth.png: depth crop, colour-mapped (PNG)
    GET  /api/frame/<row id>.png         the proposal in context: its full frame with the mask and box drawn
                                         (PNG). The store keeps crops and full-image masks, not frames: the
                                         frame comes from the MCAP recordings given to the page
                                         (`serve-web --recording`, `labeler.recordings`); 404 when none has it
    GET  /api/suggest?n=&video=          what to label next (GP entropy, else k-center on features)
    GET  /api/report                     label counts, last propagation report, jobs
    GET  /api/history?id=<proposal id>   label history of one proposal
    POST /api/label    {ids: [proposal ids], label: class | null, user?}
    POST /api/undo     {event_id?, source?}
    POST /api/propagate {tau?}
    POST /api/enqueue  {eta?}

No extra dependencies: the server is ``http.server.ThreadingHTTPServer``; the page is plain JS.

Who may use it (services/labeler/websec.py has the checks):

* every request's ``Host`` must name this server (a loopback name when it binds to loopback), so a web page
  elsewhere cannot reach it through DNS rebinding;
* every POST must be same-origin (``Origin``, when the browser sends one, equals ``Host``) and carry the
  page's per-session token (``X-Weaksight-Token``, HMAC of the session cookie the page set): a cross-site
  form or fetch has neither;
* bound beyond loopback the page needs a login: a token (``labeler.web_token``, ``serve-web --token``; one is
  made and logged when none is set), given once as ``/?token=...`` (kept in an HttpOnly cookie) or as
  ``Authorization: Bearer ...`` by scripts;
* ``Content-Length`` is checked (not a number or negative: 400, over MAX_BODY: 413) and bad input is a
  400 with the reason, never a 500.
"""

from __future__ import annotations

import json
import logging
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlparse

import cv2
import numpy as np

from services.labeler.core import Labeler
from services.labeler.features import FeatureError
from services.labeler.params import ListQuery, int_param
from services.labeler.queue import QueueError
from services.labeler.store import LabelerError
from services.labeler.store.codecs import decode_depth
from services.labeler.websec import Denied, WebGuard

if TYPE_CHECKING:
    from common.recording import FrameLookup

log = logging.getLogger("weaksight.labeler.web")
STATIC = Path(__file__).parent / "web"
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript", ".css": "text/css"}
MAX_BODY = 4 * 1024 * 1024
THUMB_FIELDS = ("rgb_blob", "depth_blob", "mask_blob", "points_blob")
PAGE_ITEMS = 60  # proposals per page of the grid (PAGE in web/app.js)


def depth_png(depth: np.ndarray) -> bytes:
    """A depth crop as a colour image: near = warm, far = cool, no reading = black."""
    valid = depth > 0
    img = np.zeros((*depth.shape, 3), np.uint8)
    if valid.any():
        d = depth[valid].astype(np.float32)
        lo, hi = float(d.min()), float(d.max())
        norm = np.zeros(depth.shape, np.uint8)
        norm[valid] = (255 * (1.0 - (d - lo) / max(hi - lo, 1.0))).astype(np.uint8)
        img = cv2.applyColorMap(norm, cv2.COLORMAP_TURBO)
        img[~valid] = 0
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes()


MASK_RGB = (255, 127, 14)  # orange: stands out on the grey/brown synthetic scenes and most real ones
MASK_ALPHA = 0.5


def frame_in_context(color: np.ndarray, mask: np.ndarray, box: tuple[int, int, int, int]) -> bytes:
    """PNG of the full frame with the proposal's mask blended in, its outline and its box."""
    if mask.shape != color.shape[:2]:
        raise LabelerError(f"mask: shape {mask.shape} does not match the frame {color.shape[:2]}")
    img = color.astype(np.float32)
    m = mask.astype(bool)
    img[m] = (1 - MASK_ALPHA) * img[m] + MASK_ALPHA * np.array(MASK_RGB, np.float32)
    out = cv2.cvtColor(img.clip(0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, MASK_RGB[::-1], 2)
    x0, y0, x1, y1 = box
    cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 255), 1)
    ok, buf = cv2.imencode(".png", out)
    return buf.tobytes()


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


BAD_INPUT = (LabelerError, QueueError, FeatureError, ValueError, TypeError, KeyError, OverflowError)


class _Handler(BaseHTTPRequestHandler):
    core: Labeler  # set on the subclass made per server
    frames: FrameLookup | None = None
    guard: WebGuard
    server_version = "weaksight-labeler/1"
    timeout = 10.0  # a client that claims a body and never sends it must not hold a thread forever
    _cookies: list[str]

    def log_message(self, fmt: str, *args: Any) -> None:
        log.debug("%s " + fmt, self.address_string(), *args)

    # --- plumbing -------------------------------------------------------------------------------------
    def _send(self, status: int, body: bytes, ctype: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for c in getattr(self, "_cookies", ()):
            self.send_header("Set-Cookie", c)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, obj: Any, status: int = 200) -> None:
        self._send(status, json.dumps(_json_safe(obj)).encode(), "application/json")

    def _error(self, status: int, text: str) -> None:
        self._json({"error": text}, status)

    def _body(self) -> dict[str, Any]:
        n = self.guard.content_length(self.headers.get("Content-Length"), MAX_BODY)
        raw = self.rfile.read(n) if n else b"{}"
        try:
            body = json.loads(raw or b"{}")
        except json.JSONDecodeError as e:
            raise LabelerError(f"request body: not valid JSON ({e})") from None
        if not isinstance(body, dict):
            raise LabelerError("request body: expected a JSON object")
        return body

    def _dispatch(self, method: str) -> None:
        self._cookies = []
        try:
            url = urlparse(self.path)
            q = {k: v[-1] for k, v in parse_qs(url.query).items()}
            login = self.guard.check(method, url.path, q, self.headers)
            if login is not None:  # /?token=...: keep it in a cookie, then show the page without it
                self.send_response(HTTPStatus.SEE_OTHER)
                self.send_header("Location", "/")
                self.send_header("Set-Cookie", login)
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            handled = self._route(method, url.path, q)
            if not handled:
                self._error(HTTPStatus.NOT_FOUND, f"{method} {url.path}: no such page or endpoint")
        except Denied as e:
            self._error(e.status, str(e))
        except BAD_INPUT as e:
            self._error(HTTPStatus.BAD_REQUEST, str(e) or type(e).__name__)
        except BrokenPipeError:
            pass
        except Exception as e:  # keep serving; the page shows the text
            log.exception("web %s %s failed", method, url.path)
            self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"{type(e).__name__}: {e}")

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        self._dispatch("GET")

    def do_POST(self) -> None:  # noqa: N802
        self._dispatch("POST")

    # --- routes ---------------------------------------------------------------------------------------
    def _route(self, method: str, path: str, q: dict[str, str]) -> bool:
        core = self.core
        if method == "GET":
            if path in ("/", "/index.html"):
                return self._static("index.html")
            if path.startswith("/static/"):
                return self._static(path[len("/static/") :])
            if path == "/api/meta":
                last = core.store.last_gp_run()
                self._json(
                    {
                        "classes": core.classes,
                        "tau": core.settings.tau,
                        "videos": core.store.videos(),
                        "n_proposals": core.store.count(),
                        "feature_model": core.features.current_version,
                        "last_gp_model": None if last is None else last["gp_model_id"],
                        "frames": "recording" if self.frames is not None else "none",
                    }
                )
                return True
            if path == "/api/items":
                res = core.list_items(ListQuery.from_params(q, limit=PAGE_ITEMS))
                for it in res["items"]:
                    for f in THUMB_FIELDS:
                        it.pop(f, None)
                self._json(res)
                return True
            if path.startswith("/api/thumb/"):
                parts = path.split("/")  # ['', 'api', 'thumb', '<id>', 'rgb.png']
                if len(parts) != 5 or parts[4] not in ("rgb.png", "depth.png"):
                    return False
                if not parts[3].isdigit():
                    raise LabelerError(f"thumb: {parts[3]!r} is not a proposal row id")
                rec = core.store.get_by_row(int(parts[3]))
                if parts[4] == "rgb.png":
                    body = core.store.blobs.get(rec.rgb_blob)  # stored as an RGB PNG already
                else:
                    body = depth_png(decode_depth(core.store.blobs.get(rec.depth_blob)))
                self._send(200, body, "image/png")
                return True
            if path.startswith("/api/frame/"):
                name = path[len("/api/frame/") :]
                if not name.endswith(".png") or not name[:-4].isdigit():
                    raise LabelerError(f"frame: {name!r} is not <proposal row id>.png")
                self._frame(int(name[:-4]))
                return True
            if path == "/api/suggest":
                self._json({"items": core.suggest(int_param(q, "n", 20), q.get("video") or None)})
                return True
            if path == "/api/report":
                self._json(core.report())
                return True
            if path == "/api/history":
                self._json({"history": core.store.history(q.get("id", ""))})
                return True
            return False
        if method == "POST":
            body = self._body()
            if path == "/api/label":
                ids = body.get("ids")
                if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
                    raise LabelerError("ids: expected a list of proposal ids")
                lab = body.get("label")
                if lab is not None and not isinstance(lab, str):
                    raise LabelerError(f"label: expected a class name or null, got {lab!r}")
                ev = core.label(ids, lab, "manual", user=str(body.get("user", "web")))
                self._json({"ok": True, "event_id": ev.event_id, "n": len(ids), "label": lab})
                return True
            if path == "/api/undo":
                self._json(core.undo(_opt_str(body, "event_id"), _opt_str(body, "source")))
                return True
            if path == "/api/propagate":
                tau = body.get("tau")
                # queues a TrainJob afterwards when the labeler is set to (the node is, by default)
                self._json(core.propagate(None if tau in (None, "") else float(tau)))
                return True
            if path == "/api/enqueue":
                eta = body.get("eta")
                job = core.enqueue_job(None if eta in (None, "") else float(eta))
                self._json({"job_id": job.job_id, "n_samples": len(job.samples), "eta": job.eta})
                return True
        return False

    def _frame(self, row: int) -> None:
        rec = self.core.store.get_by_row(row)
        if self.frames is None:
            self._error(
                HTTPStatus.NOT_FOUND,
                "frame: the store keeps crops, not full frames; serve the page with a recording "
                "(labeler serve-web --recording FILE.mcap, or labeler.recordings) to see proposals in their frame",
            )
            return
        frame = self.frames.get(rec.camera_id, rec.seq, rec.video or None)
        if frame is None:
            self._error(
                HTTPStatus.NOT_FOUND, f"frame: {rec.camera_id} seq {rec.seq} is in none of the recordings"
            )
            return
        from common.masks import rle_decode

        mask = rle_decode(self.core.store.mask(rec))
        self._send(200, frame_in_context(np.asarray(frame.color), mask, rec.box), "image/png")

    def _static(self, name: str) -> bool:
        p = (STATIC / name).resolve()
        if STATIC.resolve() not in p.parents or not p.is_file():
            return False
        body = p.read_bytes()
        if name == "index.html":  # a new session: its cookie, and its token in the page for app.js
            cookie, token = self.guard.new_session()
            self._cookies.append(cookie)
            body = body.replace(b"{{session_token}}", token.encode())
        self._send(200, body, STATIC_TYPES.get(p.suffix, "application/octet-stream"))
        return True


def _opt_str(body: dict[str, Any], name: str) -> str | None:
    v = body.get(name)
    if v is not None and not isinstance(v, str):
        raise LabelerError(f"{name}: expected a string or null, got {v!r}"[:200])
    return v


class LabelerWeb:
    """The page's server; ``port=0`` picks a free port (see ``.url``)."""

    def __init__(
        self,
        core: Labeler,
        host: str = "127.0.0.1",
        port: int = 8765,
        frames: FrameLookup | None = None,
        token: str | None = None,
    ):
        if not 0 <= port <= 65535:
            raise LabelerError(f"web port: {port} is not a TCP port (0-65535)")
        self.guard = WebGuard(host, token)
        handler = type("LabelerHandler", (_Handler,), {"core": core, "frames": frames, "guard": self.guard})
        try:
            self.httpd = ThreadingHTTPServer((host, port), handler)
        except (OSError, OverflowError) as e:
            raise LabelerError(f"web: cannot listen on {host}:{port} ({e})") from None
        self.httpd.daemon_threads = True
        self.thread: threading.Thread | None = None
        if self.guard.generated:
            log.warning(
                "labelling page beyond loopback: log in once with %s?token=%s", self.url, self.guard.token
            )

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def session_headers(self) -> dict[str, str]:
        """Headers a local script sends with its POSTs (what the page's JavaScript sends)."""
        return self.guard.script_headers()

    def start(self) -> LabelerWeb:
        self.thread = threading.Thread(
            target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2}, name="labeler-web", daemon=True
        )
        self.thread.start()
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        if self.thread is not None:
            self.thread.join(timeout=5)
