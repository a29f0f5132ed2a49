"""The dashboard's web application (Starlette): the page, its live feed, its actions.

Routes (JSON in and out; times Unix s):

| route | what |
| --- | --- |
| ``GET /`` | the page (``static/index.html``; every asset served from here: no internet needed) |
| ``GET /api/farm`` | the farm now (:meth:`cvfd.web.farm.FarmView.snapshot`) |
| ``GET /api/stream`` | the same as server-sent events, at most every :data:`STREAM_PERIOD_S` when it changed |
| ``GET /api/evidence?ws=PREFIX&task=ID`` | a task's pictures (``task_evidence``) |
| ``GET /api/session`` | ``logged_in``, ``actions_enabled`` |
| ``POST /api/login`` ``{"token"}`` / ``POST /api/logout`` | a session cookie (HttpOnly, SameSite=Strict) |
| ``POST /api/action`` ``{"workstation", "command", "payload"}`` | one of :data:`cvfd.web.hub.ACTIONS`, logged in only |

Errors are ``{"error": {"code", "message"}}`` with 400 (bad input: the protocol's own
check of the payload), 401 (not logged in), 403 (read-only dashboard), 404 (unknown
workstation), 502 (the workstation refused: its code and message), 504 (no answer).
Scripts may send ``Authorization: Bearer TOKEN`` instead of logging in.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import secrets
import time
from pathlib import Path
from typing import Any

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from cvfd.bus.protocol import ProtocolError, parse_command
from cvfd.bus.transport import BusError
from cvfd.errors import CvfdError, DataError
from cvfd.web.hub import ACTIONS, FarmHub

STATIC = Path(__file__).resolve().parent / "static"
COOKIE = "cvfd_session"
#: Shortest time between two snapshots on the live feed (s), and the longest without one.
STREAM_PERIOD_S = 0.5
STREAM_KEEPALIVE_S = 10.0
#: Largest request body read (bytes).
MAX_BODY_BYTES = 16 * 1024


def _error(status: int, code: str, message: str) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status)


class Sessions:
    """Logged-in browser sessions: random ids, each valid ``lifetime_s`` from its login."""

    def __init__(self, token: str | None, lifetime_s: float, clock=time.monotonic):
        self.token, self.lifetime_s, self._clock = token, lifetime_s, clock
        self._ids: dict[str, float] = {}

    @property
    def enabled(self) -> bool:
        return self.token is not None

    def check_token(self, given: Any) -> bool:
        return self.token is not None and isinstance(given, str) and hmac.compare_digest(given, self.token)

    def open(self) -> str:
        now = self._clock()
        self._ids = {k: t for k, t in self._ids.items() if t > now}
        sid = secrets.token_urlsafe(32)
        self._ids[sid] = now + self.lifetime_s
        return sid

    def close(self, sid: str | None) -> None:
        self._ids.pop(sid or "", None)

    def logged_in(self, request: Request) -> bool:
        auth = request.headers.get("authorization", "")
        if auth.lower().startswith("bearer ") and self.check_token(auth[7:].strip()):
            return True
        expires = self._ids.get(request.cookies.get(COOKIE, ""))
        return expires is not None and expires > self._clock()


async def _json_body(request: Request) -> dict:
    body = await request.body()
    if len(body) > MAX_BODY_BYTES:
        raise DataError(f"request body of {len(body)} bytes; at most {MAX_BODY_BYTES}")
    try:
        doc = json.loads(body or b"{}")
    except (ValueError, UnicodeDecodeError):
        raise DataError("the request body is not JSON") from None
    if not isinstance(doc, dict):
        raise DataError("the request body must be a JSON object")
    return doc


def create_app(hub: FarmHub, token: str | None, session_s: float = 12 * 3600.0) -> Starlette:
    """The dashboard on ``hub``; ``token``: the login token (None: read-only)."""
    sessions = Sessions(token, session_s)

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    async def farm(request: Request) -> Response:
        return JSONResponse(hub.view.snapshot())

    async def stream(request: Request) -> Response:
        async def feed():
            last, sent_at = None, 0.0
            while not await request.is_disconnected():
                snap = hub.view.snapshot()
                # serialised once: the farm's part is what is compared, the frame adds the time
                farm_json = json.dumps(snap["workstations"], default=str)
                now = time.monotonic()
                if farm_json != last or now - sent_at > STREAM_KEEPALIVE_S:
                    last, sent_at = farm_json, now
                    yield f'data: {{"time": {snap["time"]!r}, "workstations": {farm_json}}}\n\n'
                await asyncio.sleep(STREAM_PERIOD_S)

        return StreamingResponse(feed(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"})

    async def evidence(request: Request) -> Response:
        prefix, task = request.query_params.get("ws", ""), request.query_params.get("task", "")
        if not task.isdigit() or len(task) > 16:
            return _error(400, "bad_value", f"task: expected a task id, got {task[:40]!r}")
        try:
            parse_command("task_evidence", json.dumps({"task_id": int(task)}).encode())
        except ProtocolError as e:
            return _error(400, e.code, str(e))
        return await _send(prefix, "task_evidence", {"task_id": int(task)}, query=True)

    async def session(request: Request) -> Response:
        return JSONResponse({"logged_in": sessions.logged_in(request), "actions_enabled": sessions.enabled})

    async def login(request: Request) -> Response:
        if not sessions.enabled:
            return _read_only()
        try:
            doc = await _json_body(request)
        except DataError as e:
            return _error(400, "bad_value", str(e))
        if not sessions.check_token(doc.get("token")):
            return _error(401, "bad_token", "wrong token")
        response = JSONResponse({"logged_in": True})
        response.set_cookie(COOKIE, sessions.open(), max_age=int(session_s), httponly=True, samesite="strict")
        return response

    async def logout(request: Request) -> Response:
        sessions.close(request.cookies.get(COOKIE))
        response = JSONResponse({"logged_in": False})
        response.delete_cookie(COOKIE)
        return response

    async def action(request: Request) -> Response:
        if not sessions.enabled:
            return _read_only()
        if not sessions.logged_in(request):
            return _error(401, "not_logged_in", "log in with the dashboard's token to act on a workstation")
        try:
            doc = await _json_body(request)
            command, payload = doc.get("command"), doc.get("payload", {})
            if command not in ACTIONS:
                raise DataError(f"command: expected one of {list(ACTIONS)}, got {str(command)[:40]!r}")
            if not isinstance(payload, dict):
                raise DataError("payload: expected a JSON object")
            parse_command(command, json.dumps(payload).encode())  # the daemon's own check, here first
        except ProtocolError as e:
            return _error(400, e.code, str(e))
        except DataError as e:
            return _error(400, "bad_value", str(e))
        return await _send(str(doc.get("workstation", "")), command, payload, query=False)

    async def _send(prefix: str, command: str, payload: dict, *, query: bool) -> Response:
        if prefix not in hub.view.board.prefixes():
            return _error(404, "unknown_workstation", f"no workstation {prefix[:80]!r} is known to this dashboard")
        call = hub.query if query else hub.action
        try:
            reply = await asyncio.to_thread(call, prefix, command, payload)
        except BusError as e:
            return _error(504, "no_answer", str(e))
        except CvfdError as e:
            return _error(400, "bad_value", str(e))
        if not reply.get("ok"):
            error = reply.get("error") or {}
            return _error(502, str(error.get("code", "refused")), str(error.get("message", "refused")))
        return JSONResponse(reply)

    def _read_only() -> Response:
        return _error(
            403, "read_only", "this dashboard is read-only: set [web] token_file in its configuration to allow actions"
        )

    routes = [
        Route("/", index),
        Route("/api/farm", farm),
        Route("/api/stream", stream),
        Route("/api/evidence", evidence),
        Route("/api/session", session),
        Route("/api/login", login, methods=["POST"]),
        Route("/api/logout", logout, methods=["POST"]),
        Route("/api/action", action, methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    return Starlette(routes=routes)
