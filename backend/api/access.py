"""Operator access control for the web process (issue 9, deliverable 5): tokens and roles, the
control lock and its watchdog, the audit log, CORS, and the bearer scheme in the OpenAPI.

One ASGI middleware classifies every request by method and path (``access_policy.classify``),
so no route module knows about roles:

- ``Authorization: Bearer <token>`` names the caller; a browser may instead keep the token in
  the ``needlebench_token`` cookie (``POST /api/auth/session``), which counts for reading and
  for ``/ws/telemetry`` only: a mutating request needs the header, which another site's page
  cannot make a browser send. A WebSocket may also give ``?token=`` (stripped from the scope,
  so no access log prints it).
- No token: 401 with ``WWW-Authenticate``; a role too low: 403 saying which role is needed;
  a mutating request from a browser page of another origin: 403.
- While a client holds the control lock, a mutating control request from anyone else gets 423
  naming the holder. The e-stop (``POST /api/estop``) is never held back. Nobody needs the lock
  while nobody holds it, on an open loopback server too: scripts work without it, and take it
  when they want nobody else to interfere.
- The holder's heartbeat lapsing (``server.auth.lock_timeout_s``) drops the lock and sends the
  core ``halt_motion`` (``backend.api.deps.core_request``); its outcome shows in
  ``GET /api/control/lock`` (``last_lapse``) and the audit log.
- Every mutating request, refused or not, and every lock event is a line of the audit log.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import os
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import parse_qsl, urlencode, urlsplit

import yaml
from fastapi import APIRouter, Body, FastAPI, HTTPException, Query, Request, Response
from fastapi.middleware.cors import CORSMiddleware
from pydantic import BaseModel, Field, ValidationError
from starlette.requests import cookie_parser
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.api.access_audit import AuditLog, body_preview
from backend.api.access_lock import ControlLock, Holder, LockRefusedError
from backend.api.access_policy import (
    SAFE_METHODS,
    AccessConfig,
    AccessConfigError,
    Identity,
    Requirement,
    Role,
    classify,
    resolve_access,
)
from backend.api.deps import core_request
from backend.config import ServerConfig
from backend.settings import Settings

log = logging.getLogger(__name__)

TOKEN_COOKIE = "needlebench_token"
LEASE_HEADER = "x-control-lease"
SCOPE_KEY = "needlebench.access"
REALM = 'Bearer realm="needlebench"'
HALT_TIMEOUT_S = 2.0
WATCHDOG_PERIOD_S = 0.2  # the lapse is seen at most this late (at most timeout / 4)


# -- run-time state -------------------------------------------------------------------------
class AccessControl:
    """What the middleware and the lock routes share: the settings, the lock, the audit log."""

    def __init__(self, config: AccessConfig) -> None:
        self.config = config
        self.lock = ControlLock(config.lock_timeout_s)
        self.audit = AuditLog(config.audit_path)

    def lock_event(self, event: str, holder: Holder, **extra: Any) -> None:
        record = {"event": event, "client": holder.client, "who": holder.who, **extra}
        self.audit.write("lock", record)
        log.info("control lock %s: %r (%s)", event, holder.client, holder.who)


@dataclass(frozen=True)
class RequestAccess:
    """Who a request is, as the middleware found it, for the lock routes to read."""

    identity: Identity | None
    failure: str | None  # a token given but wrong, or a malformed header
    lease: str | None


@dataclass(frozen=True)
class Refusal:
    status: int
    detail: str
    challenge: str | None = None  # the WWW-Authenticate value of a 401

    def headers(self) -> list[tuple[bytes, bytes]]:
        out = [(b"content-type", b"application/json")]
        if self.challenge is not None:
            out.append((b"www-authenticate", self.challenge.encode()))
        return out

    def body(self) -> bytes:
        return json.dumps({"detail": self.detail}).encode()


# -- reading a request ------------------------------------------------------------------------
def _headers(scope: Scope) -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in scope.get("headers", []):
        out.setdefault(key.decode("latin-1").lower(), value.decode("latin-1"))
    return out


def _pop_query_token(scope: Scope) -> str | None:
    """The ``token`` query parameter, taken out of the scope in place: uvicorn's access log
    prints the scope's query string after the app has seen it."""
    raw = scope.get("query_string", b"")
    if b"token=" not in raw:
        return None
    pairs = parse_qsl(raw.decode("latin-1"), keep_blank_values=True)
    token = next((v for k, v in pairs if k == "token"), None)
    scope["query_string"] = urlencode([(k, v) for k, v in pairs if k != "token"]).encode()
    return token


@dataclass(frozen=True)
class Credentials:
    token: str | None
    via: str
    malformed: str | None = None
    cookie_ignored: bool = False  # a cookie on a mutating request: not a credential there


def _credentials(
    headers: dict[str, str], cookies: dict[str, str], reading: bool, query_token: str | None
) -> Credentials:
    auth = headers.get("authorization")
    if auth is not None:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() != "bearer" or not value.strip():
            return Credentials(None, "bearer", "the Authorization header must be 'Bearer <token>'")
        return Credentials(value.strip(), "bearer")
    cookie = cookies.get(TOKEN_COOKIE)
    if cookie and reading:
        return Credentials(cookie, "cookie")
    if query_token:
        return Credentials(query_token, "query")
    return Credentials(None, "none", cookie_ignored=bool(cookie))


def _origin_refusal(headers: dict[str, str], config: AccessConfig) -> Refusal | None:
    """A browser page of another origin may not act (it could not read the answer, but the
    request would still move the needle): the console's own origin and the configured ones
    may. Clients other than browsers send no Origin."""
    origin = headers.get("origin")
    if origin is None or origin.rstrip("/") in config.cors_origins:
        return None
    if urlsplit(origin).netloc == headers.get("host", ""):
        return None  # same origin: the console served by this server, under any name
    return Refusal(
        403, f"requests from a page of {origin!r} are refused (not the console's origin)"
    )


def _remote(scope: Scope) -> str:
    client = scope.get("client")
    return f"{client[0]}:{client[1]}" if client else "unknown"


# -- the middleware ---------------------------------------------------------------------------
class AccessMiddleware:
    def __init__(self, app: ASGIApp, control: AccessControl) -> None:
        self.app = app
        self.control = control

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            await self._http(scope, receive, send)
        elif scope["type"] == "websocket":
            await self._websocket(scope, receive, send)
        else:
            await self.app(scope, receive, send)

    def _identify(self, creds: Credentials) -> tuple[Identity | None, str | None]:
        config = self.control.config
        if config.open:
            return Identity("anonymous", Role.ADMIN, "open"), None
        if creds.malformed is not None:
            return None, creds.malformed
        if creds.token is not None:
            token = config.match(creds.token)
            if token is None:
                return None, f"the token ({creds.via}) is not valid"
            return Identity(token.name, token.role, creds.via), None
        if config.anonymous is not None:
            return Identity("anonymous", config.anonymous, "anonymous"), None
        return None, None

    def _check(
        self,
        need: Requirement,
        what: str,
        access: RequestAccess,
        creds: Credentials,
    ) -> Refusal | None:
        if need.role is None:
            return None
        identity = access.identity
        if access.failure is not None:
            return Refusal(401, f"{what}: {access.failure}", f'{REALM}, error="invalid_token"')
        if identity is None:
            hint = ""
            if creds.cookie_ignored:
                hint = " (the login cookie counts for reading only: send the header)"
            return Refusal(
                401,
                f"{what} needs a token with the {need.role.label} role: send "
                f"'Authorization: Bearer <token>'{hint}",
                REALM,
            )
        if identity.role < need.role and identity.via == "anonymous":
            return Refusal(
                401,
                f"{what} ({need.purpose}) needs the {need.role.label} role: without a token you "
                f"have {identity.role.label}; send 'Authorization: Bearer <token>'",
                REALM,
            )
        if identity.role < need.role:
            return Refusal(
                403,
                f"{what} ({need.purpose}) needs the {need.role.label} role; {identity.name} has "
                f"{identity.role.label}",
            )
        if need.locked and self.control.lock.blocks(identity, access.lease):
            return Refusal(
                423,
                f"{what}: the control lock is held by {self.control.lock.held_by()}; "
                "others may watch (an admin may take it over: POST /api/control/lock)",
            )
        return None

    def _access(
        self, scope: Scope, headers: dict[str, str], reading: bool
    ) -> tuple[RequestAccess, Credentials]:
        cookies = cookie_parser(headers.get("cookie", ""))
        # a query token counts for the WebSocket only; taken out of any scope, so no log has it
        query_token = _pop_query_token(scope)
        websocket = scope["type"] == "websocket"
        creds = _credentials(headers, cookies, reading, query_token if websocket else None)
        identity, failure = self._identify(creds)
        lease = headers.get(LEASE_HEADER)
        access = RequestAccess(identity, failure, lease)
        scope[SCOPE_KEY] = access
        return access, creds

    async def _http(self, scope: Scope, receive: Receive, send: Send) -> None:
        method, path = scope["method"], scope["path"]
        headers = _headers(scope)
        reading = method in SAFE_METHODS
        access, creds = self._access(scope, headers, reading)
        need = classify(method, path)
        refusal = None if reading else _origin_refusal(headers, self.control.config)
        refusal = refusal or self._check(need, f"{method} {path}", access, creds)
        started = time.monotonic()
        if refusal is not None:
            if not reading:
                self._audit(scope, headers, access, refusal.status, started, None, refusal.detail)
            await _send_refusal(refusal, send)
            return
        if need.locked and access.identity is not None:
            self.control.lock.touch(access.identity, access.lease)
        if reading:
            await self.app(scope, receive, send)
            return
        tee = _BodyTee(receive)
        audited = False

        async def send_audited(message: Message) -> None:
            # written before the client sees the answer: whoever saw it finds it in the log
            nonlocal audited
            if message["type"] == "http.response.start" and not audited:
                audited = True
                self._audit(scope, headers, access, int(message["status"]), started, tee, None)
            await send(message)

        try:
            await self.app(scope, tee, send_audited)
        finally:
            if not audited:  # the app failed before it answered
                self._audit(scope, headers, access, 500, started, tee, None)

    async def _websocket(self, scope: Scope, receive: Receive, send: Send) -> None:
        headers = _headers(scope)
        access, creds = self._access(scope, headers, reading=True)
        path = scope["path"]
        refusal = _origin_refusal(headers, self.control.config)
        refusal = refusal or self._check(classify("GET", path), f"WebSocket {path}", access, creds)
        if refusal is None:
            await self.app(scope, receive, send)
            return
        await receive()  # websocket.connect
        if "websocket.http.response" in scope.get("extensions", {}):
            await send(
                {
                    "type": "websocket.http.response.start",
                    "status": refusal.status,
                    "headers": refusal.headers(),
                }
            )
            await send({"type": "websocket.http.response.body", "body": refusal.body()})
        else:
            await send({"type": "websocket.close", "code": 1008, "reason": refusal.detail[:120]})

    def _audit(
        self,
        scope: Scope,
        headers: dict[str, str],
        access: RequestAccess,
        status: int,
        started: float,
        tee: _BodyTee | None,
        refused: str | None,
    ) -> None:
        identity = access.identity
        holder = self.control.lock.holder
        record: dict[str, Any] = {
            "who": identity.name if identity else "unauthenticated",
            "role": identity.role.label if identity else None,
            "via": identity.via if identity else None,
            "remote": _remote(scope),
            "method": scope["method"],
            "path": scope["path"],
            "query": scope.get("query_string", b"").decode("latin-1") or None,
            "status": status,
            "outcome": "refused" if refused else ("ok" if status < 400 else "error"),
            "duration_ms": round(1e3 * (time.monotonic() - started), 2),
            "lock_holder": holder.client if holder else None,
        }
        if refused is not None:
            record["detail"] = refused
            length = headers.get("content-length", "0")
            record["body_bytes"] = int(length) if length.isdigit() else length[:40]
        elif tee is not None:
            record.update(tee.summary(headers.get("content-type", "")))
        self.control.audit.write("request", record)


async def _send_refusal(refusal: Refusal, send: Send) -> None:
    body = refusal.body()
    headers = [*refusal.headers(), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": refusal.status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class _BodyTee:
    """``receive`` passed through, summing the body as the app reads it."""

    def __init__(self, receive: Receive) -> None:
        self._receive = receive
        self._hash = hashlib.sha256()
        self._head = bytearray()
        self.size = 0

    async def __call__(self) -> Message:
        message = await self._receive()
        if message["type"] == "http.request":
            chunk = message.get("body", b"")
            self._hash.update(chunk)
            self.size += len(chunk)
            if len(self._head) < 1024:
                self._head += chunk[: 1024 - len(self._head)]
        return message

    def summary(self, content_type: str) -> dict[str, Any]:
        if not self.size:
            return {"body_bytes": 0}
        return {
            "body_bytes": self.size,
            "body_sha256": self._hash.hexdigest(),
            "body": body_preview(bytes(self._head), content_type),
        }


# -- the watchdog -----------------------------------------------------------------------------
async def _halt(app: FastAPI, control: AccessControl, holder: Holder) -> None:
    """The holder went silent: ask the core to halt motion, and say what came of it."""
    lapse = control.lock.last_lapse
    assert lapse is not None
    reason = (
        f"the control lock holder {holder.client!r} (token {holder.who}) sent no heartbeat "
        f"for {control.lock.timeout_s:g} s"
    )
    log.warning("control lock lapsed: %s; halting motion", reason)
    runtime = getattr(app.state, "runtime", None)
    if runtime is None:
        lapse.halt = {"sent": False, "ok": False, "detail": "the bench is starting or stopping"}
    else:
        try:
            result = await core_request(
                runtime, "halt_motion", {"reason": reason}, timeout_s=HALT_TIMEOUT_S
            )
            lapse.halt = {"sent": True, "ok": True, "detail": "motion halted", "result": result}
        except HTTPException as exc:
            lapse.halt = {
                "sent": True,
                "ok": False,
                "status": exc.status_code,
                "detail": str(exc.detail),
            }
            log.warning("halt_motion refused by the core (%s): %s", exc.status_code, exc.detail)
    control.lock_event("lapsed", holder, reason=reason, halt=lapse.halt)


async def watchdog(app: FastAPI, control: AccessControl) -> None:
    """Check the holder's heartbeat on monotonic deadlines, for as long as the app runs."""
    period = min(WATCHDOG_PERIOD_S, control.lock.timeout_s / 4)
    deadline = time.monotonic()
    while True:
        deadline += period
        await asyncio.sleep(max(0.0, deadline - time.monotonic()))
        holder = control.lock.expire()
        if holder is None:
            continue
        try:
            await _halt(app, control, holder)
        except Exception:  # the watchdog must outlive anything one halt does
            log.exception("control lock watchdog: the halt failed")


@contextlib.asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Runs inside the app's own lifespan (FastAPI merges an included router's): the runtime
    exists while the watchdog runs."""
    control: AccessControl = app.state.access
    log.info(control.config.describe())
    for warning in control.config.warnings:
        log.warning("access: %s", warning)
    task = asyncio.create_task(watchdog(app, control), name="control-lock-watchdog")
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


# -- routes -----------------------------------------------------------------------------------
router = APIRouter(tags=["access"], lifespan=_lifespan)

LOCK_ERRORS: dict[int | str, dict[str, Any]] = {
    403: {"description": "taking over or force-releasing someone else's lock needs admin"},
    409: {"description": "this client does not hold the lock (nobody does)"},
    423: {"description": "another client holds the lock"},
}


class Whoami(BaseModel):
    mode: str = Field(description="open (loopback, no tokens: everyone is admin) or tokens")
    authenticated: bool
    name: str | None = Field(description="the token's name, or anonymous")
    role: str | None = Field(description="viewer, operator, admin; null: none")
    via: str | None = Field(description="bearer, cookie, query, anonymous, open")
    anonymous: str = Field(description="what a request without a token may do: none, viewer")


class LockHolder(BaseModel):
    client: str
    who: str = Field(description="the token's name that took it")
    role: str
    acquired_at_epoch_s: float
    heartbeat_age_s: float
    expires_in_s: float


class LockLapse(BaseModel):
    client: str
    who: str
    at_epoch_s: float
    halt: dict[str, Any] = Field(description="sent, ok, detail (and status) of halt_motion")


class LockStatus(BaseModel):
    held: bool
    holder: LockHolder | None
    you_hold: bool
    timeout_s: float = Field(description="the heartbeat must come more often than this")
    lapses: int = Field(description="holders dropped for a missed heartbeat since start")
    last_lapse: LockLapse | None


class LockGrant(LockStatus):
    lease: str = Field(
        description="send it back as the X-Control-Lease header with the heartbeat and every "
        "control request (a header, not a cookie: each browser tab is a client of its own)"
    )


class LockRequest(BaseModel):
    model_config = {"json_schema_extra": {"examples": [{"client": "sweep-script"}]}}

    client: str = Field("unnamed", min_length=1, max_length=80, description="who holds it, shown")
    takeover: bool = Field(False, description="admin only: take it from its present holder")


def _request_access(request: Request) -> RequestAccess:
    access = request.scope.get(SCOPE_KEY)
    return access if isinstance(access, RequestAccess) else RequestAccess(None, None, None)


def _control(request: Request) -> AccessControl:
    control: AccessControl = request.app.state.access
    return control


def _caller(request: Request) -> tuple[AccessControl, Identity, str | None]:
    access = _request_access(request)
    if access.identity is None:  # the middleware lets no such request through; say so anyway
        raise HTTPException(401, "a token is needed", headers={"WWW-Authenticate": REALM})
    return _control(request), access.identity, access.lease


def _lock_status(
    control: AccessControl, identity: Identity | None, lease: str | None
) -> LockStatus:
    return LockStatus.model_validate(control.lock.status(identity, lease))


def _refused(exc: LockRefusedError) -> HTTPException:
    return HTTPException(exc.status, exc.detail)


@router.get("/api/auth", response_model=Whoami)
async def whoami(request: Request) -> Whoami:
    """Who this request is, and whether the server wants tokens (the console asks this to
    decide whether to show its login)."""
    config = _control(request).config
    identity = _request_access(request).identity
    return Whoami(
        mode="open" if config.open else "tokens",
        authenticated=identity is not None and identity.via in ("bearer", "cookie", "query"),
        name=identity.name if identity else None,
        role=identity.role.label if identity else None,
        via=identity.via if identity else None,
        anonymous=config.anonymous.label if config.anonymous else "none",
    )


@router.post(
    "/api/auth/session",
    response_model=Whoami,
    responses={401: {"description": "no valid bearer token given"}},
)
async def login(request: Request, response: Response) -> Whoami:
    """Keep the bearer token in an HttpOnly, SameSite=Strict cookie for this browser, so that
    its page loads and the telemetry WebSocket are authenticated (mutating requests still send
    the header)."""
    access = _request_access(request)
    config = _control(request).config
    token = request.headers.get("authorization", "").partition(" ")[2].strip()
    if not config.open and (access.identity is None or access.identity.via != "bearer"):
        raise HTTPException(
            401,
            access.failure or "send the token as 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": REALM},
        )
    if token and not config.open:
        response.set_cookie(
            TOKEN_COOKIE, token, httponly=True, samesite="strict", secure=_https(request)
        )
    return await whoami(request)


@router.delete("/api/auth/session", response_model=Whoami)
async def logout(request: Request, response: Response) -> Whoami:
    """Forget this browser's login cookie."""
    response.delete_cookie(TOKEN_COOKIE, httponly=True, samesite="strict")
    return await whoami(request)


def _https(request: Request) -> bool:
    return request.url.scheme in ("https", "wss")


@router.get("/api/control/lock", response_model=LockStatus)
async def lock_status(request: Request) -> LockStatus:
    """Who holds the control lock (never their lease), and the last holder that lapsed."""
    access = _request_access(request)
    return _lock_status(_control(request), access.identity, access.lease)


@router.post("/api/control/lock", response_model=LockGrant, responses=LOCK_ERRORS)
async def acquire_lock(
    request: Request,
    body: Annotated[LockRequest | None, Body()] = None,
) -> LockGrant:
    """Take the control lock (its holder: renew it). While held, others' control requests get
    423; the holder must heartbeat (``POST /api/control/heartbeat``, or any control request)
    more often than ``timeout_s`` or the lock drops and motion halts."""
    control, identity, lease = _caller(request)
    want = body or LockRequest()
    try:
        holder, previous = control.lock.acquire(identity, want.client, lease, want.takeover)
    except LockRefusedError as exc:
        raise _refused(exc) from None
    if previous is not None:
        control.lock_event(
            "taken_over", holder, previous=previous.client, previous_who=previous.who
        )
    elif holder.lease != lease:
        control.lock_event("acquired", holder)
    status = _lock_status(control, identity, holder.lease)
    return LockGrant(**status.model_dump(), lease=holder.lease)


@router.post("/api/control/heartbeat", response_model=LockStatus, responses=LOCK_ERRORS)
async def heartbeat(request: Request) -> LockStatus:
    """The holder is still there."""
    control, identity, lease = _caller(request)
    try:
        control.lock.heartbeat(identity, lease)
    except LockRefusedError as exc:
        raise _refused(exc) from None
    return _lock_status(control, identity, lease)


@router.delete("/api/control/lock", response_model=LockStatus, responses=LOCK_ERRORS)
async def release_lock(
    request: Request,
    force: Annotated[bool, Query(description="admin: release someone else's lock")] = False,
) -> LockStatus:
    """Give the control lock back (an admin, with ``force``, anyone's)."""
    control, identity, lease = _caller(request)
    try:
        released = control.lock.release(identity, lease, force)
    except LockRefusedError as exc:
        raise _refused(exc) from None
    control.lock_event("released", released, by=identity.name)
    return _lock_status(control, identity, lease)


# -- installing it ----------------------------------------------------------------------------
def server_section(path: Path) -> ServerConfig:
    """The bench file's ``server`` section alone: the web side needs no device registry for it
    (a replay's bench names replay backends)."""
    try:
        data = yaml.safe_load(path.read_text()) or {}
        return ServerConfig.model_validate(data.get("server") or {})
    except (OSError, yaml.YAMLError, ValidationError, AttributeError) as exc:
        raise AccessConfigError(f"{path}: the server section cannot be read: {exc}") from None


def access_config(settings: Settings) -> AccessConfig:
    """The access settings ``settings`` serve with (raises AccessConfigError if they must not)."""
    server = server_section(settings.config_path())
    host = settings.host or server.host
    run_token = settings.run_token.get_secret_value() if settings.run_token else None
    return resolve_access(server, host, settings.port, os.environ, run_token)


def install(app: FastAPI, settings: Settings) -> AccessControl:
    """Put access control in front of ``app``: call before the routes and the console mount
    (the lock routes must come first), with CORS outside it so refusals carry CORS headers."""
    control = AccessControl(access_config(settings))
    app.state.access = control
    app.add_middleware(AccessMiddleware, control=control)
    app.add_middleware(
        CORSMiddleware,
        allow_origins=list(control.config.cors_origins),
        allow_methods=["GET", "HEAD", "POST", "PUT", "PATCH", "DELETE"],
        allow_headers=["Authorization", "Content-Type", "X-Control-Lease"],
    )
    app.include_router(router)
    _declare_security(app, control.config)
    return control


ERROR_SCHEMA = {
    "type": "object",
    "properties": {"detail": {"type": "string"}},
    "required": ["detail"],
}


def _error(description: str) -> dict[str, Any]:
    return {"description": description, "content": {"application/json": {"schema": ERROR_SCHEMA}}}


def _declare_security(app: FastAPI, config: AccessConfig) -> None:
    """The bearer scheme in the OpenAPI (``/docs`` shows Authorize), and on each operation
    what the middleware may answer besides the route: 401, 403, and 423 under the lock."""
    build: Callable[[], dict[str, Any]] = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        _patch_schema(schema, config)
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _patch_schema(schema: dict[str, Any], config: AccessConfig) -> None:
    schema.setdefault("components", {}).setdefault("securitySchemes", {})["bearer"] = {
        "type": "http",
        "scheme": "bearer",
        "description": "a token from the bench file's server.auth.tokens, "
        "NEEDLEBENCH_{VIEWER,OPERATOR,ADMIN}_TOKEN or serve --generate-token; an open "
        "loopback server (no tokens) needs none",
    }
    for path, operations in schema.get("paths", {}).items():
        for method, op in operations.items():
            if method.upper() not in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE"):
                continue
            need = classify(method.upper(), path)
            if need.role is None:
                op["security"] = []
                continue
            if not config.open:
                optional = need.role <= (config.anonymous or 0)
                op["security"] = [{"bearer": []}, *([{}] if optional else [])]
            responses = op.setdefault("responses", {})
            responses.setdefault("401", _error("no token, or not a valid one"))
            responses.setdefault("403", _error(f"needs the {need.role.label} role"))
            if need.locked:
                responses.setdefault("423", _error("another client holds the control lock"))
