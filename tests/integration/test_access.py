"""Operator access control (issue 9, deliverable 5): tokens and roles, the control lock and its
watchdog, the audit log, and the refusal to serve a non-loopback address without a token.

One simulated bench is served for the module with tokens configured (a viewer and an operator
from environment variables, an operator written in the bench file, and the admin token
``--generate-token`` prints); the rest runs in-process against ``create_app`` without its
lifespan (no bench: a request the access layer lets through meets 503, one it refuses never
gets that far) or against the policy functions themselves.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets.sync.client as ws_client
import yaml
from typer.testing import CliRunner
from websockets.exceptions import InvalidStatus

from backend.api.access_lock import ControlLock, LockRefusedError
from backend.api.access_policy import (
    AccessConfigError,
    Identity,
    Role,
    classify,
    is_loopback,
    resolve_access,
)
from backend.app import create_app
from backend.cli import build
from backend.config import ServerConfig
from backend.settings import Settings
from tests.conftest import ROOT, SIM, Served, free_port, serving, sim_bench_file

VIEWER = "viewer-token-" + "v" * 24
OPERATOR = "operator-token-" + "o" * 24
SCRIPT = "script-token-" + "s" * 24  # written in the bench file
LOCK_TIMEOUT_S = 2.0
ENV = {"NB_TEST_VIEWER": VIEWER, "NB_TEST_OPERATOR": OPERATOR}


def bench_with_auth(tmp: Path, auth: dict[str, Any], host: str = "127.0.0.1") -> Path:
    """The shipped simulated bench with ``server.auth`` set, writing under ``tmp``."""
    return sim_bench_file(tmp, host=host, auth=auth)


AUTH = {
    "tokens": [
        {"name": "viewer1", "role": "viewer", "token_env": "NB_TEST_VIEWER"},
        {"name": "op", "role": "operator", "token_env": "NB_TEST_OPERATOR"},
        {"name": "script", "role": "operator", "token": SCRIPT},
    ],
    "anonymous": "none",
    "lock_timeout_s": LOCK_TIMEOUT_S,
}


def client(url: str, token: str | None = None, **headers: str) -> httpx.Client:
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    return httpx.Client(base_url=url, timeout=10.0, headers=headers)


@dataclass
class Bench:
    served: Served
    admin_token: str  # the generated one
    audit: Path
    anon: httpx.Client
    viewer: httpx.Client
    script: httpx.Client  # a second operator
    admin: httpx.Client

    def client(self, token: str | None = None, **headers: str) -> httpx.Client:
        return client(self.served.url, token, **headers)

    def audit_lines(self) -> list[dict[str, Any]]:
        return [json.loads(line) for line in self.audit.read_text().splitlines()]


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bench]:
    tmp = tmp_path_factory.mktemp("access")
    path = bench_with_auth(tmp, AUTH)
    with contextlib.ExitStack() as stack:
        mp = stack.enter_context(pytest.MonkeyPatch.context())
        for key, value in ENV.items():
            mp.setenv(key, value)
        s = stack.enter_context(
            serving(tmp, "serve", "--config", str(path), "--no-viz", "--generate-token")
        )
        found = re.search(r"admin token for this run \(shown once\): (\S+)", s.log.read_text())
        assert found, s.log.read_text()
        admin = found.group(1)
        clients = [stack.enter_context(client(s.url, t)) for t in (None, VIEWER, SCRIPT, admin)]
        yield Bench(s, admin, tmp / "data" / "audit.jsonl", *clients)


@pytest.fixture
def op(bench: Bench) -> Iterator[httpx.Client]:
    """The operator, with the bench back to idle and the lock free."""
    bench.admin.delete("/api/control/lock", params={"force": True})
    if bench.admin.get("/api/controller").json()["state"] in ("faulted", "estopped"):
        bench.admin.post("/api/controller/reset")
    with bench.client(OPERATOR) as client:
        yield client
        client.delete("/api/control/lock")
        client.post("/api/controller/stop")


@contextlib.contextmanager
def heartbeating(bench: Bench, lease: str, period_s: float = 0.2) -> Iterator[list[int]]:
    """The holder's heartbeat from a thread, as a client would send it; its answers."""
    codes: list[int] = []
    stop = threading.Event()
    client = bench.client(OPERATOR, **{"X-Control-Lease": lease})

    def beat() -> None:
        while not stop.wait(period_s):
            codes.append(client.post("/api/control/heartbeat").status_code)

    thread = threading.Thread(target=beat, name="test-heartbeat")
    thread.start()
    try:
        yield codes
    finally:
        stop.set()
        thread.join(15)
        client.close()


# -- the served bench ---------------------------------------------------------------------------
def test_without_a_token_only_public_paths_answer(bench: Bench) -> None:
    anon = bench.anon
    r = anon.get("/api/controller")
    assert r.status_code == 401
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert "viewer role" in r.json()["detail"]
    r = anon.post("/api/controller/stop")
    assert r.status_code == 401
    assert "operator role" in r.json()["detail"]
    assert anon.post("/api/estop").status_code == 401
    assert anon.get("/api/health").json()["status"] == "ok"  # liveness stays public
    assert anon.get("/").status_code == 200  # the console (its login)
    assert anon.get("/api/auth").json() == {
        "mode": "tokens",
        "authenticated": False,
        "name": None,
        "role": None,
        "via": None,
        "anonymous": "none",
    }
    spec = anon.get("/openapi.json").json()
    assert spec["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    stop = spec["paths"]["/api/controller/stop"]["post"]
    assert stop["security"] == [{"bearer": []}]
    assert {"401", "403", "423"} <= set(stop["responses"])
    assert "423" not in spec["paths"]["/api/estop"]["post"]["responses"]
    with pytest.raises(InvalidStatus) as refused:
        ws_client.connect(bench.served.url.replace("http", "ws") + "/ws/telemetry", open_timeout=5)
    assert refused.value.response.status_code == 401


def test_a_wrong_token_is_told_so(bench: Bench) -> None:
    with bench.client("not-a-token-of-this-bench") as c:
        r = c.get("/api/devices")
    assert r.status_code == 401
    assert 'error="invalid_token"' in r.headers["www-authenticate"]
    r = bench.anon.get("/api/devices", headers={"Authorization": "Basic dXNlcjpwdw=="})
    assert r.status_code == 401
    assert "Bearer <token>" in r.json()["detail"]


def test_a_viewer_reads_everything_and_controls_nothing(bench: Bench) -> None:
    viewer = bench.viewer
    assert viewer.get("/api/controller").status_code == 200
    assert len(viewer.get("/api/devices").json()) == 6
    assert viewer.get("/api/control/lock").json()["held"] is False
    # validating a plan changes nothing: a viewer may
    assert viewer.post("/api/plans/validate", json={}).status_code == 200
    for method, path, body in (
        ("POST", "/api/controller/pause", None),
        ("PUT", "/api/controller/reference", {"waveform": "constant", "offset_deg": 5}),
        ("POST", "/api/estop", None),
        ("POST", "/api/control/lock", {"client": "viewer"}),
    ):
        r = viewer.request(method, path, json=body)
        assert r.status_code == 403, (path, r.text)
        assert "needs the operator role; viewer1 has viewer" in r.json()["detail"]
    r = viewer.delete("/api/recordings/some-session")
    assert r.status_code == 403
    assert "admin role" in r.json()["detail"]
    ws_url = bench.served.url.replace("http", "ws") + "/ws/telemetry"
    with ws_client.connect(f"{ws_url}?token={VIEWER}", open_timeout=5) as ws:
        assert "controller" in json.loads(ws.recv(timeout=5))
    with ws_client.connect(
        ws_url, additional_headers={"Cookie": f"needlebench_token={VIEWER}"}, open_timeout=5
    ) as ws:
        assert "seq" in json.loads(ws.recv(timeout=5))


def test_an_operator_controls_and_an_admin_configures(bench: Bench, op: httpx.Client) -> None:
    r = op.put("/api/controller/reference", json={"waveform": "constant", "offset_deg": 3})
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "running"
    assert op.post("/api/controller/stop").json()["state"] == "armed"
    gains = op.get("/api/controller").json()["gains"]
    r = op.put("/api/controller/gains", json=gains)
    assert r.status_code == 403
    assert "admin role" in r.json()["detail"]
    r = bench.admin.put("/api/controller/gains", json=gains)
    assert r.status_code == 200, r.text
    assert bench.admin.get("/api/auth").json()["role"] == "admin"


def test_the_lock_holder_controls_others_watch_and_estop_goes_through(
    bench: Bench, op: httpx.Client
) -> None:
    grant = op.post("/api/control/lock", json={"client": "sweep-script"})
    assert grant.status_code == 200, grant.text
    lease = grant.json()["lease"]
    op.headers["X-Control-Lease"] = lease
    other, admin = bench.script, bench.admin
    with heartbeating(bench, lease):
        status = bench.viewer.get("/api/control/lock").json()
        assert status["holder"]["client"] == "sweep-script", status
        assert status["holder"]["who"] == "op"
        assert "lease" not in json.dumps(status)
        r = other.put("/api/controller/reference", json={"waveform": "constant"})
        assert r.status_code == 423
        assert "'sweep-script' (token op, operator" in r.json()["detail"]
        assert admin.post("/api/controller/pause").status_code == 423  # admin too, unless...
        assert other.post("/api/control/lock", json={"client": "me"}).status_code == 423
        assert op.put("/api/controller/reference", json={"waveform": "constant"}).is_success
        # the e-stop is any operator's, whoever holds the lock
        r = other.post("/api/estop")
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "estopped"
        assert op.post("/api/controller/reset").status_code == 200
        # ...an admin takes the lock over
        r = other.post("/api/control/lock", json={"client": "me", "takeover": True})
        assert r.status_code == 403
        r = admin.post("/api/control/lock", json={"client": "supervisor", "takeover": True})
        assert r.status_code == 200
        assert r.json()["holder"]["client"] == "supervisor"
        supervisor = {"X-Control-Lease": r.json()["lease"]}
        assert op.post("/api/controller/stop").status_code == 423
        assert op.post("/api/control/heartbeat").status_code == 423
        assert admin.delete("/api/control/lock").status_code == 423  # the lease names a holder
        assert admin.delete("/api/control/lock", headers=supervisor).json()["held"] is False
    assert op.post("/api/control/heartbeat").status_code == 409  # nobody holds it
    events = [(a["event"], a["client"]) for a in bench.audit_lines() if a["kind"] == "lock"]
    assert events[-3:] == [
        ("acquired", "sweep-script"),
        ("taken_over", "supervisor"),
        ("released", "supervisor"),
    ]


def test_a_lapsed_heartbeat_drops_the_lock_and_halts_motion(bench: Bench, op: httpx.Client) -> None:
    grant = op.post("/api/control/lock", json={"client": "laptop"}).json()
    op.headers["X-Control-Lease"] = grant["lease"]
    with heartbeating(bench, grant["lease"]) as beats:
        assert op.put("/api/controller/reference", json={"waveform": "constant"}).is_success
        time.sleep(LOCK_TIMEOUT_S + 1.0)
        status = op.get("/api/control/lock").json()
    # heartbeats kept it beyond its timeout
    assert status["you_hold"] is True, status
    assert beats
    assert set(beats) == {200}
    # then silence: the watchdog drops it and sends the core halt_motion
    deadline = time.monotonic() + LOCK_TIMEOUT_S + 5.0
    while time.monotonic() < deadline and status["lapses"] == grant["lapses"]:
        time.sleep(0.1)
        status = op.get("/api/control/lock").json()
    while time.monotonic() < deadline and not status["last_lapse"]["halt"]["sent"]:
        time.sleep(0.1)
        status = op.get("/api/control/lock").json()
    assert status["held"] is False
    assert status["lapses"] == grant["lapses"] + 1
    lapse = status["last_lapse"]
    assert lapse["client"] == "laptop"
    assert lapse["who"] == "op"
    assert lapse["halt"]["sent"] is True, lapse
    if lapse["halt"]["ok"]:  # the core knows halt_motion: the controller no longer runs
        assert op.get("/api/controller").json()["state"] != "running"
    else:  # not in the core yet: refused, logged, carried on
        assert lapse["halt"]["status"] == 400, lapse
    lapsed = [a for a in bench.audit_lines() if a.get("event") == "lapsed"]
    assert lapsed[-1]["client"] == "laptop"
    assert lapsed[-1]["halt"]["sent"] is True


def test_a_page_of_another_origin_may_not_act(bench: Bench, op: httpx.Client) -> None:
    r = op.post("/api/controller/stop", headers={"Origin": "http://evil.example"})
    assert r.status_code == 403
    assert "evil.example" in r.json()["detail"]
    r = op.post("/api/controller/stop", headers={"Origin": bench.served.url})
    assert r.status_code != 403  # the console's own page may (409: nothing to stop)
    r = op.options(
        "/api/controller/stop",
        headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "POST"},
    )
    assert "access-control-allow-origin" not in r.headers


def test_every_mutating_request_is_audited_and_no_token_is_logged(bench: Bench) -> None:
    bench.viewer.post("/api/controller/pause")
    bench.script.post("/api/recordings/no-such-session/events", json={"label": "audit me"})
    lines = bench.audit_lines()
    refused = [a for a in lines if a.get("who") == "viewer1" and a.get("path") is not None]
    assert refused[-1]["path"] == "/api/controller/pause"
    assert refused[-1]["status"] == 403
    assert refused[-1]["outcome"] == "refused"
    rec = lines[-1]
    assert rec["who"] == "script"
    assert rec["path"] == "/api/recordings/no-such-session/events"
    assert rec["method"] == "POST"
    assert rec["role"] == "operator"
    assert rec["remote"].startswith("127.0.0.1:")
    assert rec["body_bytes"] > 0
    assert len(rec["body_sha256"]) == 64
    assert "audit me" in rec["body"]
    assert isinstance(rec["status"], int)
    assert rec["t_iso"].endswith("Z")
    assert abs(rec["t_epoch_s"] - time.time()) < 60
    assert not [a for a in lines if a.get("method") == "GET"]  # reads are not audited
    audit = bench.audit.read_text()
    log = bench.served.log.read_text()
    for secret in (VIEWER, OPERATOR, SCRIPT, bench.admin_token):
        assert secret not in audit
    for secret in (VIEWER, OPERATOR, SCRIPT):
        assert secret not in log
    assert log.count(bench.admin_token) == 1  # printed once, at start
    assert "access: tokens required - viewer1 (viewer, $NB_TEST_VIEWER)" in log
    assert "token is written in the bench file" in log  # the script token's warning


# -- refusing to start ----------------------------------------------------------------------------
def test_a_non_loopback_bind_without_a_token_refuses_before_listening(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``needlebench serve --host 0.0.0.0`` on the shipped bench (no token): exit 2 with the
    reason, before anything listens or any process starts (run in-process: nothing binds)."""
    for var in (
        "NEEDLEBENCH_VIEWER_TOKEN",
        "NEEDLEBENCH_OPERATOR_TOKEN",
        "NEEDLEBENCH_ADMIN_TOKEN",
    ):
        monkeypatch.delenv(var, raising=False)
    port = free_port()
    args = ["serve", "--config", str(SIM), "--host", "0.0.0.0", "--port", str(port), "--no-viz"]
    result = CliRunner().invoke(build(), args)
    assert result.exit_code == 2, result.output
    assert "refusing to serve on '0.0.0.0'" in result.output
    assert "--generate-token" in result.output
    with socket.socket() as s, pytest.raises(ConnectionRefusedError):
        s.connect(("127.0.0.1", port))


@pytest.mark.parametrize(
    ("host", "loopback"),
    [
        ("127.0.0.1", True),
        ("127.0.0.2", True),
        ("::1", True),
        ("[::1]", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.1.20", False),
        ("bench.lab.example", False),
        ("", False),
    ],
)
def test_loopback_is_told_apart(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback


def server(auth: dict[str, Any] | None = None) -> ServerConfig:
    return ServerConfig.model_validate({"auth": auth or {}})


def test_resolving_tokens_refuses_every_unsafe_setting() -> None:
    assert resolve_access(server(), "127.0.0.1", 8000, {}).open
    viewer_only = server({"tokens": [{"name": "v", "role": "viewer", "token_env": "V"}]})
    with pytest.raises(AccessConfigError, match="not loopback"):
        resolve_access(viewer_only, "0.0.0.0", 8000, {"V": VIEWER})
    with pytest.raises(AccessConfigError, match="environment variable V is not set"):
        resolve_access(viewer_only, "127.0.0.1", 8000, {})
    with pytest.raises(AccessConfigError, match="at least 16"):
        resolve_access(viewer_only, "127.0.0.1", 8000, {"V": "short"})
    two = server(
        {
            "tokens": [
                {"name": "a", "role": "viewer", "token_env": "A"},
                {"name": "b", "role": "admin", "token_env": "B"},
            ]
        }
    )
    with pytest.raises(AccessConfigError, match="same secret"):
        resolve_access(two, "127.0.0.1", 8000, {"A": VIEWER, "B": VIEWER})
    # an operator from the environment, or a generated admin token, lets it serve anywhere
    cfg = resolve_access(server(), "0.0.0.0", 8000, {"NEEDLEBENCH_OPERATOR_TOKEN": OPERATOR})
    assert [(t.name, t.role) for t in cfg.tokens] == [("env_operator", Role.OPERATOR)]
    cfg = resolve_access(viewer_only, "10.0.0.5", 8000, {"V": VIEWER}, run_token=SCRIPT)
    generated = cfg.match(SCRIPT)
    assert generated is not None
    assert generated.role is Role.ADMIN
    assert cfg.match(VIEWER + "x") is None
    assert "http://10.0.0.5:8000" in cfg.cors_origins
    assert VIEWER not in repr(cfg)
    assert SCRIPT not in cfg.describe()
    with pytest.raises(ValueError, match="token_env"):
        server({"tokens": [{"name": "x", "role": "admin"}]})


def test_shipped_bench_files_carry_no_token() -> None:
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        tokens = (yaml.safe_load(path.read_text()).get("server") or {}).get("auth", {})
        assert not [t for t in tokens.get("tokens", []) if "token" in t], path


# -- the rule table and the lock, in-process ------------------------------------------------------
def test_every_route_is_classified() -> None:
    """Reads are a viewer's, mutations an operator's under the lock, with the written
    exceptions; a mutating path nobody wrote a rule for falls to the operator, under the lock."""
    assert classify("GET", "/api/controller").role is Role.VIEWER
    assert classify("GET", "/ws/telemetry").role is Role.VIEWER
    assert classify("POST", "/api/runs/start") == classify("DELETE", "/api/queue/q-1")
    assert classify("POST", "/api/runs/start").role is Role.OPERATOR
    assert classify("POST", "/api/runs/start").locked
    assert classify("POST", "/api/new/thing").locked
    estop = classify("POST", "/api/estop")
    assert estop.role is Role.OPERATOR
    assert not estop.locked
    assert classify("DELETE", "/api/recordings/{recording_id}").role is Role.ADMIN
    assert classify("PUT", "/api/controller/gains").role is Role.ADMIN
    assert classify("POST", "/api/calibration/fbg").role is Role.ADMIN
    assert classify("POST", "/api/plans/validate").role is Role.VIEWER
    assert classify("GET", "/api/health").role is None
    assert classify("GET", "/docs").role is None


async def _requests(app: Any, calls: list[tuple[str, str, str | None]]) -> list[int]:
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as c:
        out = []
        for method, path, token in calls:
            headers = {"Authorization": f"Bearer {token}"} if token else {}
            out.append((await c.request(method, path, headers=headers)).status_code)
        return out


def test_anonymous_viewers_where_configured(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("NB_TEST_OPERATOR", OPERATOR)
    auth = {
        "tokens": [{"name": "op", "role": "operator", "token_env": "NB_TEST_OPERATOR"}],
        "anonymous": "viewer",
    }
    app = create_app(Settings(config=bench_with_auth(tmp_path, auth), port=8000, viz=False))
    codes = asyncio.run(
        _requests(
            app,
            [
                ("GET", "/api/controller", None),  # let through: no bench here, 503
                ("POST", "/api/controller/stop", None),
                ("POST", "/api/controller/stop", OPERATOR),
            ],
        )
    )
    assert codes == [503, 401, 503]  # 401: a token would help
    spec = app.openapi()
    assert spec["paths"]["/api/controller"]["get"]["security"] == [{"bearer": []}, {}]


def test_an_open_loopback_server_makes_everyone_admin(tmp_path: Path) -> None:
    app = create_app(Settings(config=bench_with_auth(tmp_path, {}), port=8000, viz=False))
    assert app.state.access.config.open
    codes = asyncio.run(
        _requests(app, [("DELETE", "/api/recordings/x", None), ("GET", "/api/auth", None)])
    )
    assert codes == [503, 200]
    assert "security" not in app.openapi()["paths"]["/api/controller/stop"]["post"]
    with pytest.raises(AccessConfigError, match="not loopback"):
        create_app(Settings(config=bench_with_auth(tmp_path, {}), host="0.0.0.0", viz=False))


def test_the_lock_lapses_on_its_clock() -> None:
    now = [0.0]
    lock = ControlLock(3.0, mono=lambda: now[0], wall=lambda: 1000.0 + now[0])
    alice, bob = Identity("alice", Role.OPERATOR, "bearer"), Identity("bob", Role.ADMIN, "bearer")
    holder, _ = lock.acquire(alice, "console", None, takeover=False)
    assert lock.holds(alice, holder.lease)
    assert lock.blocks(alice, None)
    assert not lock.holds(bob, holder.lease)  # a lease is its identity's only
    with pytest.raises(LockRefusedError) as refused:
        lock.acquire(bob, "bob's script", None, takeover=False)
    assert refused.value.status == 423
    assert "'console' (token alice" in refused.value.detail
    now[0] = 2.9
    lock.touch(alice, holder.lease)
    now[0] = 5.8
    assert lock.expire() is None
    now[0] = 6.0
    expired = lock.expire()
    assert expired is not None
    assert expired.lease == holder.lease
    assert lock.holder is None
    assert lock.last_lapse is not None
    assert lock.last_lapse.at_epoch_s == 1006.0
    with pytest.raises(LockRefusedError) as refused:
        lock.heartbeat(alice, holder.lease)
    assert refused.value.status == 409
    assert "lapsed" in refused.value.detail
