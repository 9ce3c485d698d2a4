"""`tca view`: a local web page that shows central live, served by central's own client.

The server holds one :class:`modules.Module` (``tca-view-<pid>``); every read and every
action of the page goes through central as any module's would. The message log is
read from central's SQLite file (its path comes from central's ``ping``), read-only.

Endpoints (JSON; the page polls ``/api/state`` about once a second):

=========================  ==========================================================
GET  /api/state            modules, resources, task trees, constraints, facts, questions,
                           new log records (``?log_after=SEQ&pattern=**&timepoints=0``)
GET  /api/explain?node=N   why a node is where it is
GET  /api/history?key=K    the history of a fact
GET  /api/solve            the soft-constraint solution and its violations
POST /api/goal             ``{"name", "data": JSON text, "label"?}`` a top-level goal or command
POST /api/node             ``{"op": "suspend"|"resume"|"kill", "node"}``
POST /api/constrain        ``{"expr", "soft"?, "id"?}``; a rejection is 409 with the conflict
                           and ``explanation`` (plain sentences)
POST /api/retract          ``{"id"}``
POST /api/set              ``{"key", "value": JSON text}``
POST /api/answer           ``{"id", "text"}`` answers a module's question (see ask.py)
=========================  ==========================================================

Bound to a loopback address the page needs no login. Bound to any other address (e.g.
``--host 0.0.0.0``) every request must carry the server's token -- ``?token=T`` (the page's
URL; the server then keeps it in an HttpOnly cookie), the ``tca_view_token`` cookie or an
``X-TCA-Token`` header -- or it gets 401: the page can steer the robot.

stdlib only (http.server); the page is vanilla JS and SVG from ``static/``.
"""
from __future__ import annotations

import hmac
import ipaddress
import json
import logging
import os
import secrets
import sqlite3
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable
from urllib.parse import parse_qs, quote, urlsplit

if TYPE_CHECKING:  # pragma: no cover
    from tca.blackboard.facts import Fact

from tca.errors import DataError, MessageError, NotConnected, Refused, TcaError, Timeout

from . import ask as askmod

__all__ = ["View", "ViewServer", "serve", "explain_conflict", "is_loopback", "DEFAULT_PORT", "TOKEN_COOKIE"]

log = logging.getLogger("tca.view")

DEFAULT_PORT = 8765
STATIC = Path(__file__).resolve().parent / "static"
_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
          "/index.html": ("index.html", "text/html; charset=utf-8"),
          "/app.js": ("app.js", "text/javascript; charset=utf-8"),
          "/style.css": ("style.css", "text/css; charset=utf-8")}
TOKEN_COOKIE = "tca_view_token"
_QUIET_ERRORS = (BrokenPipeError, ConnectionResetError, ConnectionAbortedError)
"""A client (browser tab, screenshot) that went away mid-response: nothing to report."""
_MAX_FACTS = 1000
_MAX_LOG = 2000
_MAX_BODY = 1 << 20
_CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
        "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'")


class HttpError(Exception):
    def __init__(self, status: int, kind: str, message: str, **extra: Any) -> None:
        super().__init__(message)
        self.status, self.doc = status, {"ok": False, "kind": kind, "message": message, **extra}


# -- plain words ----------------------------------------------------------------------------
def _item_words(item: dict[str, Any]) -> str:
    if item.get("type") == "fact":
        return (f"the fact {item.get('key')} = {json.dumps(item.get('value'))}"
                f" (written by {item.get('writer') or '?'})")
    return f"the constraint {item.get('id')}: {item.get('expr')} (owned by {item.get('owner') or '?'})"


def explain_conflict(conflict: list[dict[str, Any]]) -> list[str]:
    """A blackboard conflict (``Inconsistent.conflict``) as plain sentences."""
    if not conflict:
        return ["The blackboard refused the change: the hard constraints would have no solution."]
    proposed = [c for c in conflict if c.get("proposed")]
    others = [c for c in conflict if not c.get("proposed")]
    lines = []
    if proposed:
        p = proposed[0]
        what = (f"setting {p.get('key')} to {json.dumps(p.get('value'))}" if p.get("type") == "fact"
                else f"adding the constraint {p.get('expr')}")
        lines.append(f"Refused: {what} would leave the hard constraints with no solution.")
    else:
        lines.append("Refused: the hard constraints would have no solution.")
    if others:
        lines.append("It cannot hold together with:")
        lines += [f"• {_item_words(c)}" for c in others]
    cons = [c for c in others if c.get("type") != "fact"]
    facts = [c for c in others if c.get("type") == "fact"]
    advice = []
    if cons:
        advice.append("retract " + " or ".join(str(c.get("id")) for c in cons))
    if facts:
        advice.append("change " + " or ".join(str(c.get("key")) for c in facts))
    if advice:
        lines.append("To make room for it: " + ", or ".join(advice) + ". Nothing on the board changed.")
    return lines


def _error(e: BaseException) -> HttpError:
    from tca.blackboard.errors import BlackboardError, Inconsistent, NotFound, ParseError

    if isinstance(e, HttpError):
        return e
    if isinstance(e, Inconsistent):
        return HttpError(409, "inconsistent", str(e), conflict=e.conflict, explanation=explain_conflict(e.conflict))
    if isinstance(e, ParseError):
        return HttpError(400, "parse_error", str(e), position=getattr(e, "position", -1))
    if isinstance(e, NotFound):
        return HttpError(404, "not_found", str(e))
    if isinstance(e, BlackboardError):
        return HttpError(409, "blackboard", str(e))
    if isinstance(e, NotConnected):
        return HttpError(502, "unreachable", str(e))
    if isinstance(e, Timeout):
        return HttpError(504, "timeout", str(e))
    if isinstance(e, DataError):
        return HttpError(400, "bad_data", str(e))
    if isinstance(e, MessageError):
        status = {"unknown_message": 404, "bad_data": 400, "bad_request": 400}.get(e.kind, 409)
        return HttpError(status, e.kind, str(e))
    if isinstance(e, TcaError):
        return HttpError(409, "error", str(e))
    log.exception("tca view: unexpected error")
    return HttpError(500, "internal", f"{type(e).__name__}: {e}")


def _json_arg(text: Any, what: str) -> Any:
    """A value the page typed as JSON text (already-parsed values pass through)."""
    if not isinstance(text, str):
        return text
    if not text.strip():
        return None
    try:
        return json.loads(text)
    except ValueError:
        raise HttpError(400, "bad_request", f"{what} must be JSON (for example 0.3, \"A\", [1, 2] or "
                                            f"{{\"x\": 1}}), got {text!r}") from None


# -- the view: what the page asks, answered through central ------------------------------------
class View:
    """The viewer's client of central: one module, plus the log file."""

    def __init__(self, connect: str | None = None, *, db: str | None = None, name: str | None = None,
                 timeout: float = 10.0) -> None:
        from tca.sdk import Module

        self.m = Module(name or f"tca-view-{os.getpid()}", connect=connect, timeout=timeout)
        self._db_override = db
        self.db: str | None = db
        self.central: dict[str, Any] = {}

    @property
    def name(self) -> str:
        return self.m.name

    def connect(self, retry_for: float = 5.0) -> "View":
        self.m.connect(retry_for=retry_for)
        self._ping()
        return self

    def close(self) -> None:
        self.m.close()

    def _ping(self) -> dict[str, Any]:
        self.central = self.m.ping(timeout=2.0)
        if not self._db_override:
            self.db = self.central.get("db")
        return self.central

    # -- reads ------------------------------------------------------------------------------
    def state(self, log_after: int = 0, pattern: str = "**", timepoints: bool = False) -> dict[str, Any]:
        from tca.blackboard.expr import is_timepoint

        out: dict[str, Any] = {"ok": True, "now": time.time(), "me": self.name, "address": self.m.address,
                               "errors": {}}

        def part(key: str, fn: Callable[[], Any]) -> None:
            try:
                out[key] = fn()
            except Exception as e:  # one failing part must not blank the page
                err = _error(e)
                out["errors"][key] = err.doc["message"]
                if isinstance(e, (NotConnected, Timeout)):
                    out["ok"] = False

        part("central", self._ping)
        if not out["ok"]:
            out["errors"] = {"central": f"central at {self.m.address} does not answer: "
                                        f"{out['errors'].get('central', '')}"}
            return out

        def modules() -> dict[str, Any]:
            snap = self.m.modules()
            snap["modules"] = [x for x in snap["modules"] if x["name"] != self.name]
            snap["resources"] = [r for r in snap.get("resources", []) if r.get("owner") != self.name]
            return snap

        part("snapshot", modules)
        part("trees", lambda: [t.to_dict() for t in self.m.tree()])
        part("constraints", lambda: self.m.bb.constraints())

        def facts() -> dict[str, Any]:
            fs = self.m.bb.query(pattern or "**")
            hidden = 0
            if not timepoints:
                keep = [f for f in fs if not is_timepoint(f.key)]
                hidden = len(fs) - len(keep)
                fs = keep
            total = len(fs)
            return {"facts": [_short_fact(f) for f in fs[:_MAX_FACTS]], "total": total,
                    "hidden_timepoints": hidden, "pattern": pattern}

        part("facts", facts)
        part("questions", lambda: askmod.questions(self.m))
        part("log", lambda: self.log(after=log_after))
        return out

    def log(self, after: int = 0, limit: int = _MAX_LOG) -> dict[str, Any]:
        if not self.db:
            return {"records": [], "available": False, "why": "central did not say where its database is"}
        if not os.path.exists(self.db):
            return {"records": [], "available": False,
                    "why": f"the log file {self.db} is not on this machine (give tca view --db PATH)"}
        from tca.router.msglog import read_log

        try:
            rows = read_log(self.db, after_seq=after, limit=limit)
        except sqlite3.Error as e:
            return {"records": [], "available": False, "why": f"cannot read {self.db}: {e}"}
        for r in rows:
            d = r.get("data")
            if d is not None and len(d) > 128:
                r["data"] = d[:128] + "…"
        return {"records": rows, "available": True, "db": self.db}

    def explain(self, node: str) -> Any:
        return self.m.explain(_node_ref(node))

    def history(self, key: str) -> Any:
        return [_short_fact(f) for f in self.m.bb.history(key)]

    def solve(self) -> Any:
        return self.m.bb.solve()

    # -- actions ----------------------------------------------------------------------------
    def add_goal(self, req: dict[str, Any]) -> dict[str, Any]:
        name = str(req.get("name") or "").strip()
        if not name:
            raise HttpError(400, "bad_request", "choose the goal's message name")
        data = _json_arg(req.get("data"), "the goal's data")
        label = (str(req.get("label") or "").strip()) or None
        info = self.m.message_info(name)
        if info.cls not in ("goal", "command"):
            raise Refused(f"message {name!r} is a {info.cls} message; only goals and commands make task trees",
                          msg=name)
        if info.fmt is not None and isinstance(data, list) and info.fmt.text.startswith("{") \
                and ":" not in info.fmt.text.split(",")[0]:
            data = tuple(data)  # a positional struct, written as a JSON list (as `tca goal` does)
        send = self.m.expand_goal if info.cls == "goal" else self.m.execute_command
        node = send(name, data, label=label, parent=0)
        return {"ok": True, "node": node, "class": info.cls, "name": name}

    def node_op(self, req: dict[str, Any]) -> Any:
        op = req.get("op")
        if op not in ("suspend", "resume", "kill"):
            raise HttpError(400, "bad_request", f"op must be suspend, resume or kill, not {op!r}")
        return getattr(self.m, op)(_node_ref(req.get("node")))

    def constrain(self, req: dict[str, Any]) -> dict[str, Any]:
        expr = str(req.get("expr") or "").strip()
        if not expr:
            raise HttpError(400, "bad_request", "type a constraint, for example rover.speed <= 0.5")
        soft = req.get("soft")
        if soft in ("", None):
            soft = None
        else:
            try:
                soft = float(soft)
            except (TypeError, ValueError):
                raise HttpError(400, "bad_request", f"the soft weight must be a number, got {soft!r}") from None
        cid = (str(req.get("id") or "").strip()) or None
        return {"ok": True, "id": self.m.bb.constrain(expr, soft=soft, id=cid)}

    def retract(self, req: dict[str, Any]) -> dict[str, Any]:
        self.m.bb.retract(str(req.get("id") or ""))
        return {"ok": True}

    def set_fact(self, req: dict[str, Any]) -> Any:
        key = str(req.get("key") or "").strip()
        if not key:
            raise HttpError(400, "bad_request", "give the fact's key")
        return self.m.bb.set(key, _json_arg(req.get("value"), "the value")).to_json()

    def answer(self, req: dict[str, Any]) -> Any:
        text = req.get("text")
        if text is None or not str(text).strip():
            raise HttpError(400, "bad_request", "type an answer first")
        by = str(req.get("by") or "").strip() or "a person (tca view)"
        return {"ok": True, "question": askmod.answer(self.m, str(req.get("id") or ""), str(text), by=by)}


def _node_ref(node: Any) -> int | str:
    if node is None or node == "":
        raise HttpError(400, "bad_request", "which node? give its id or label")
    if isinstance(node, int):
        return node
    s = str(node).strip()
    return int(s) if s.isdigit() else s


def _short_fact(f: Fact) -> dict[str, Any]:
    d = f.to_json()
    return {k: d[k] for k in ("key", "value", "type", "version", "ts", "writer", "deleted")}


# -- HTTP --------------------------------------------------------------------------------------
class _Handler(BaseHTTPRequestHandler):
    server: "ViewServer"
    protocol_version = "HTTP/1.1"
    server_version = "tca-view"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (http.server's name)
        log.debug("%s " + format, self.address_string(), *args)

    # -- plumbing ------------------------------------------------------------------------------
    def handle(self) -> None:
        try:
            super().handle()
        except _QUIET_ERRORS:
            self.close_connection = True

    def finish(self) -> None:
        try:
            super().finish()
        except _QUIET_ERRORS:
            pass

    def _send(self, status: int, body: bytes, ctype: str, headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Content-Security-Policy", _CSP)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, doc: Any, headers: dict[str, str] | None = None) -> None:
        self._send(status, json.dumps(doc, default=str).encode(), "application/json", headers)

    def _token_given(self) -> tuple[str | None, bool]:
        """The token this request carries and whether it came in the URL (then set as a cookie)."""
        q = parse_qs(urlsplit(self.path).query).get("token")
        if q:
            return q[-1], True
        header = self.headers.get("X-TCA-Token")
        if header:
            return header, False
        for part in (self.headers.get("Cookie") or "").split(";"):
            k, _, v = part.strip().partition("=")
            if k == TOKEN_COOKIE:
                return v, False
        return None, False

    def _authorized(self) -> bool:
        """True if no token is needed or the request has the right one; otherwise answers 401."""
        token = self.server.token
        if token is None:
            return True
        given, _ = self._token_given()
        if given is not None and hmac.compare_digest(given.encode(), token.encode()):
            return True
        self._json(401, {"ok": False, "kind": "unauthorized",
                         "message": "this viewer is served beyond this machine and needs its token: open the URL "
                                    "`tca view` printed (it ends in ?token=...), or send the header X-TCA-Token"},
                   headers={"WWW-Authenticate": 'Token realm="tca view"'})
        return False

    def _cookie_header(self) -> dict[str, str]:
        given, in_url = self._token_given()
        if self.server.token is None or not in_url:
            return {}
        return {"Set-Cookie": f"{TOKEN_COOKIE}={quote(given or '')}; Path=/; HttpOnly; SameSite=Strict"}

    def _host_ok(self) -> bool:
        allowed = self.server.allowed_hosts
        return allowed is None or (self.headers.get("Host") or "").lower() in allowed

    def _run(self, fn: Callable[[], Any]) -> None:
        try:
            self._json(200, fn())
        except Exception as e:
            err = _error(e)
            self._json(err.status, err.doc)

    # -- methods ----------------------------------------------------------------------------
    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        if not self._host_ok():
            self._json(403, {"ok": False, "kind": "forbidden", "message": "unexpected Host header"})
            return
        if not self._authorized():
            return
        url = urlsplit(self.path)
        q = {k: v[-1] for k, v in parse_qs(url.query).items()}
        view = self.server.view
        if url.path in _FILES:
            name, ctype = _FILES[url.path]
            self._send(200, (STATIC / name).read_bytes(), ctype, self._cookie_header())
        elif url.path == "/api/state":
            self._run(lambda: view.state(log_after=_int(q.get("log_after"), 0), pattern=q.get("pattern", "**"),
                                         timepoints=q.get("timepoints") in ("1", "true")))
        elif url.path == "/api/explain":
            self._run(lambda: view.explain(q.get("node", "")))
        elif url.path == "/api/history":
            self._run(lambda: view.history(q.get("key", "")))
        elif url.path == "/api/solve":
            self._run(view.solve)
        elif url.path == "/api/questions":
            self._run(lambda: askmod.questions(view.m))
        elif url.path == "/favicon.ico":
            self._send(204, b"", "image/x-icon")
        else:
            self._json(404, {"ok": False, "kind": "not_found", "message": f"no page {url.path}"})

    def do_POST(self) -> None:
        if not self._host_ok():
            self._json(403, {"ok": False, "kind": "forbidden", "message": "unexpected Host header"})
            return
        if not self._authorized():
            return
        origin = self.headers.get("Origin")
        if origin and urlsplit(origin).netloc.lower() != (self.headers.get("Host") or "").lower():
            self._json(403, {"ok": False, "kind": "forbidden", "message": "cross-origin request refused"})
            return
        if (self.headers.get("Content-Type") or "").split(";")[0].strip() != "application/json":
            self._json(415, {"ok": False, "kind": "bad_request", "message": "send JSON (Content-Type: application/json)"})
            return
        n = _int(self.headers.get("Content-Length"), 0)
        if n > _MAX_BODY:
            self._json(413, {"ok": False, "kind": "bad_request", "message": "request too large"})
            return
        try:
            req = json.loads(self.rfile.read(n) or b"{}")
            if not isinstance(req, dict):
                raise ValueError("not an object")
        except ValueError:
            self._json(400, {"ok": False, "kind": "bad_request", "message": "the request body is not a JSON object"})
            return
        view = self.server.view
        routes: dict[str, Callable[[dict[str, Any]], Any]] = {
            "/api/goal": view.add_goal, "/api/node": view.node_op, "/api/constrain": view.constrain,
            "/api/retract": view.retract, "/api/set": view.set_fact, "/api/answer": view.answer}
        fn = routes.get(urlsplit(self.path).path)
        if fn is None:
            self._json(404, {"ok": False, "kind": "not_found", "message": f"no action {self.path}"})
            return
        self._run(lambda: fn(req))


def _int(v: Any, default: int) -> int:
    try:
        return int(v)
    except (TypeError, ValueError):
        return default


class ViewServer(ThreadingHTTPServer):
    """The page's HTTP server around a connected :class:`View`."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, view: View, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 token: str | None = None) -> None:
        """``token``: required of every request; a non-loopback ``host`` always needs one (generated
        when not given), a loopback one only if given."""
        self.view = view
        self.token: str | None = token or (None if is_loopback(host) else secrets.token_urlsafe(18))
        super().__init__((host, port), _Handler)
        self.host: str = str(self.server_address[0])
        self.port: int = int(self.server_address[1])
        if host in ("", "0.0.0.0", "::"):
            self.allowed_hosts: set[str] | None = None  # exposed on purpose: any Host
        else:
            names = {host, "127.0.0.1", "localhost", "[::1]"} if host in ("127.0.0.1", "localhost", "::1") else {host}
            self.allowed_hosts = {f"{h}:{self.port}".lower() for h in names}
        self._thread: threading.Thread | None = None

    @property
    def exposed(self) -> bool:
        """True when bound beyond loopback (other machines can reach the page)."""
        return not is_loopback(self.host)

    @property
    def url(self) -> str:
        """The page's address (with ``?token=`` when one is needed)."""
        h = self.host if self.host not in ("0.0.0.0", "::", "") else "127.0.0.1"
        if ":" in h:
            h = f"[{h}]"
        return f"http://{h}:{self.port}/" + (f"?token={quote(self.token)}" if self.token else "")

    def handle_error(self, request: Any, client_address: Any) -> None:
        import sys

        if isinstance(sys.exc_info()[1], _QUIET_ERRORS):
            return
        super().handle_error(request, client_address)

    def start(self) -> "ViewServer":
        """Serve on a background thread (tests, reports); ``close()`` stops it."""
        self._thread = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.1},
                                        name="tca-view-http", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if self._thread is not None:
            self.shutdown()
            self._thread.join(timeout=5)
            self._thread = None
        self.server_close()
        self.view.close()


def is_loopback(host: str) -> bool:
    """True for addresses only this machine reaches (127.0.0.0/8, ::1, localhost)."""
    if host.lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def serve(connect: str | None = None, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
          db: str | None = None, timeout: float = 10.0, *, background: bool = False,
          token: str | None = None) -> ViewServer:
    """Connect to central and serve the page; blocks unless ``background``."""
    view = View(connect, db=db, timeout=timeout).connect(retry_for=2.0)
    try:
        srv = ViewServer(view, host, port, token=token)
    except BaseException:
        view.close()
        raise
    if background:
        return srv.start()
    try:
        srv.serve_forever(poll_interval=0.2)
    finally:
        srv.server_close()
        view.close()
    return srv
