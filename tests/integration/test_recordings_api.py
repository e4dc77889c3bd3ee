"""Session recordings over REST (issue 8) on the served simulated bench: the real HTTP stack,
the core in its own process, the wall clock. The downloaded file is read with the `mcap`
package itself, not with our reader."""

from __future__ import annotations

import io
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets.sync.client as ws_client
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer

from tests.conftest import ROOT, SIM, Served

RECORD_S = 2.0
PREFIX = f"apitest-{os.getpid()}"


def _sessions_dir() -> Path:
    """The served bench writes its sessions under the repository (sim.yaml's data_dir, relative
    to the server's working directory, the repository root)."""
    return ROOT / yaml.safe_load(SIM.read_text())["server"]["data_dir"] / "sessions"


def _stop_running(api: httpx.Client) -> None:
    running = api.get("/api/recordings").json()["running"]
    if running is not None:
        api.post(f"/api/recordings/{running}/stop", timeout=30.0)


@pytest.fixture
def api(served_bench: Served) -> Iterator[httpx.Client]:
    """A client; afterwards no recording of ours runs and no file of ours is left."""
    with served_bench.client() as client:
        _stop_running(client)
        yield client
        running = client.get("/api/recordings").json()["running"]
        if running is not None and running.startswith(PREFIX):
            client.post(f"/api/recordings/{running}/stop", timeout=30.0)
    for path in _sessions_dir().glob(f"{PREFIX}*"):
        path.unlink()


def _row(api: httpx.Client, sid: str) -> dict[str, Any]:
    listing = api.get("/api/recordings")
    assert listing.status_code == 200, listing.text
    rows = {r["id"]: r for r in listing.json()["recordings"]}
    assert sid in rows, sorted(rows)
    return rows[sid]


def _live_recording(served: Served) -> dict[str, Any] | None:
    url = served.url.replace("http", "ws") + "/ws/telemetry"
    with ws_client.connect(url, open_timeout=5) as ws:
        msg = json.loads(ws.recv(timeout=5))
    assert "recording" in msg, sorted(msg)
    live: dict[str, Any] | None = msg["recording"]
    return live


def test_record_mark_stop_list_download_and_delete(api: httpx.Client, served_bench: Served) -> None:
    sid = f"{PREFIX}-trial"
    r = api.post("/api/recordings", json={"name": sid, "operator": "ana", "notes": "api test"})
    assert r.status_code == 201, r.text
    started = time.monotonic()
    assert r.headers["location"] == f"/api/recordings/{sid}"
    row = r.json()
    assert row["id"] == sid
    assert row["running"] is True
    assert row["unfinished"] is False
    assert row["operator"] == "ana"
    assert row["download"] is None

    # while it runs: one recording at a time, no download, no delete, live counters
    again = api.post("/api/recordings", json={"name": f"{PREFIX}-other"})
    assert again.status_code == 409
    assert "already recording" in again.json()["detail"]
    assert api.get(f"/api/recordings/{sid}/download").status_code == 409
    assert api.delete(f"/api/recordings/{sid}").status_code == 409
    time.sleep(RECORD_S / 2)
    mark = api.post(f"/api/recordings/{sid}/events", json={"label": "puncture", "note": "felt"})
    assert mark.status_code == 201, mark.text
    assert mark.json()["recorded"] is True
    assert mark.json()["label"] == "puncture"
    blank = api.post(f"/api/recordings/{sid}/events", json={"label": "  "})
    assert blank.status_code == 422
    assert api.post(f"/api/recordings/{sid}/events", json={"note": "x"}).status_code == 422
    # the writer is a process of its own: what it has written shows once it has started
    deadline = time.monotonic() + 30.0
    while True:
        listing = api.get("/api/recordings").json()
        assert listing["running"] == sid
        live_row = next(r for r in listing["recordings"] if r["id"] == sid)
        assert live_row["running"] is True
        if live_row["topics"]["controller"]["messages"] > 0 or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert live_row["topics"]["controller"]["messages"] > 0
    assert (
        live_row["topics"]["controller"]["offered"] >= live_row["topics"]["controller"]["messages"]
    )
    assert live_row["drops"]["backpressure"] == 0
    live = _live_recording(served_bench)
    assert live is not None
    assert live["path"].endswith(f"{sid}.mcap")
    assert live["topics"]["controller"]["written"] > 0
    time.sleep(max(0.0, RECORD_S - (time.monotonic() - started)))

    r = api.post(f"/api/recordings/{sid}/stop", json={"notes": "done"}, timeout=30.0)
    assert r.status_code == 200, r.text
    done = r.json()
    assert done["running"] is False
    assert done["unfinished"] is False
    assert done["problem"] is None
    assert done["duration_s"] == pytest.approx(RECORD_S, abs=1.5)
    assert done["metadata"]["session"]["operator"] == "ana"
    assert done["metadata"]["session"]["notes"] == "api test"
    assert done["metadata"]["session_end"]["notes"] == "done"
    names = [a["name"] for a in done["attachments"]]
    assert any(n.startswith("bench/") for n in names), names
    assert any(n.startswith("needle/") for n in names), names
    assert [(e["label"], e["note"]) for e in done["events"]] == [("puncture", "felt")]
    assert 0.0 < done["events"][0]["t_s"] < done["duration_s"]
    assert done["drops"]["backpressure"] == 0
    assert done["drops"]["errors"] == 0
    assert api.post(f"/api/recordings/{sid}/stop").status_code == 409  # finished
    late = api.post(f"/api/recordings/{sid}/events", json={"label": "target reached"})
    assert late.status_code == 409
    assert "not being recorded" in late.json()["detail"]
    assert _live_recording(served_bench) is None

    # the list and the summary agree; the file read with mcap's own reader has the same counts
    row = _row(api, sid)
    assert row["running"] is False
    assert row["download"] == f"/api/recordings/{sid}/download"
    assert row["start_time"] is not None
    detail = api.get(f"/api/recordings/{sid}").json()
    assert detail["topics"] == row["topics"]
    assert detail["events"] == done["events"]
    got = api.get(row["download"])
    assert got.status_code == 200
    assert got.headers["content-type"] == "application/octet-stream"
    assert f"{sid}.mcap" in got.headers["content-disposition"]
    assert len(got.content) == row["size_bytes"]
    reader = make_reader(io.BytesIO(got.content))
    summary = reader.get_summary()
    assert summary is not None
    assert summary.statistics is not None
    counts = {
        summary.channels[cid].topic: n
        for cid, n in summary.statistics.channel_message_counts.items()
    }
    assert counts == {t: c["messages"] for t, c in row["topics"].items()}
    assert sum(counts.values()) == row["messages"]
    assert {"controller", "events", "devices/em"} <= set(counts)
    drops = {m.name: m.metadata for m in reader.iter_metadata()}["drops"]
    for topic, raw in drops.items():
        stored = json.loads(raw)
        assert stored["written"] == counts[topic], topic
        assert stored["sequence_gaps"] == row["topics"][topic]["sequence_gaps"], topic
    events = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["events"])]
    assert [(e["label"], e["note"]) for e in events] == [("puncture", "felt")]

    # delete: gone from the list and the disk
    assert api.delete(f"/api/recordings/{sid}").status_code == 204
    assert not (_sessions_dir() / f"{sid}.mcap").exists()
    assert api.get(f"/api/recordings/{sid}").status_code == 404
    assert api.delete(f"/api/recordings/{sid}").status_code == 404
    assert api.get(f"/api/recordings/{sid}/download").status_code == 404
    assert sid not in {r["id"] for r in api.get("/api/recordings").json()["recordings"]}


def test_refusals_unknown_and_invalid(api: httpx.Client) -> None:
    unknown = f"{PREFIX}-never"
    for method, url, body in [
        ("GET", f"/api/recordings/{unknown}", None),
        ("GET", f"/api/recordings/{unknown}/download", None),
        ("DELETE", f"/api/recordings/{unknown}", None),
        ("POST", f"/api/recordings/{unknown}/stop", {}),
        ("POST", f"/api/recordings/{unknown}/events", {"label": "puncture"}),
    ]:
        r = api.request(method, url, json=body)
        assert r.status_code == 404, (method, url, r.text)
        assert unknown in r.json()["detail"]
    # ids that are not session names never reach the file system
    assert api.get("/api/recordings/bad name!").status_code == 422
    assert api.get("/api/recordings/.hidden/download").status_code == 422
    assert api.get("/api/recordings/..%2F..%2Fpyproject.toml/download").status_code in (404, 422)
    r = api.post("/api/recordings", json={"name": "../escape"})
    assert r.status_code == 422
    r = api.post("/api/recordings", json={"operator": "x" * 201})
    assert r.status_code == 422
    assert api.get("/api/recordings").json()["running"] is None


def _unfinished_file(path: Path) -> None:
    """A session as a kill leaves it: header, metadata and a chunk, but no summary."""
    with path.open("wb") as f:
        w = Writer(f, chunk_size=64)
        w.start(profile="needlebench", library="test")
        w.add_metadata("session", {"operator": "bo", "start_time_epoch_s": "1700000000.0"})
        schema = w.register_schema("t", "jsonschema", b"{}")
        channel = w.register_channel("controller", "json", schema)
        for i in range(50):
            w.add_message(channel, log_time=i, data=b"{}", publish_time=i, sequence=i)
        f.flush()  # never finished


def test_unfinished_and_foreign_files_are_listed_with_what_to_do(
    api: httpx.Client, tmp_path: Path
) -> None:
    root = _sessions_dir()
    root.mkdir(parents=True, exist_ok=True)
    unfinished, junk = f"{PREFIX}-killed", f"{PREFIX}-junk"
    _unfinished_file(root / f"{unfinished}.mcap")
    (root / f"{junk}.mcap").write_bytes(b"not an mcap file at all")
    outside = tmp_path / "elsewhere.mcap"
    _unfinished_file(outside)
    (root / f"{PREFIX}-link.mcap").symlink_to(outside)

    rows = {r["id"]: r for r in api.get("/api/recordings").json()["recordings"]}
    killed = rows[unfinished]
    assert killed["unfinished"] is True
    assert killed["running"] is False
    assert "needlebench recording repair" in killed["problem"]
    assert f"{unfinished}.mcap" in killed["problem"]
    assert killed["operator"] == "bo"
    assert killed["start_time_epoch_s"] == 1700000000.0
    assert killed["drops"] is None
    assert rows[junk]["unfinished"] is True
    assert "not a readable MCAP session" in rows[junk]["problem"]
    assert f"{PREFIX}-link" not in rows  # it resolves outside the sessions directory
    assert api.get(f"/api/recordings/{PREFIX}-link/download").status_code == 404
    detail = api.get(f"/api/recordings/{unfinished}").json()
    assert detail["metadata"]["session"]["operator"] == "bo"
    assert detail["events"] is None
    # an unfinished file downloads as it is (to repair elsewhere) and deletes
    got = api.get(f"/api/recordings/{unfinished}/download")
    assert got.status_code == 200
    assert got.content == (root / f"{unfinished}.mcap").read_bytes()
    assert api.delete(f"/api/recordings/{junk}").status_code == 204
    assert api.delete(f"/api/recordings/{unfinished}").status_code == 204
    assert outside.exists()
