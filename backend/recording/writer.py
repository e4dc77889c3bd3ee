"""The session recorder: every sample offered from the loop's thread, written by a process of
its own.

The loop calls ``offer(topic, sample)``, which never blocks: the sample goes into a bounded
queue, or, when the writer has fallen that far behind, is counted as a back-pressure drop of its
topic (never hidden, never waited for). Sequence gaps of each topic (a device or the bus lost
samples before they reached the recorder) are counted too.

Encoding (JSON, JPEG) and compression cost about a quarter of a core at the bench's full rates;
on the loop's interpreter they would take its lock for that share of the time and move the
loop's jitter. So a sender thread pickles the queue in batches down a pipe (pickling is the
only cost left here) and a writer process (``_write_session``) encodes
(``backend.recording.encode``) and writes MCAP: one channel per topic, log time = host receive
time and publish time = device time (both on the epoch clock: the bench clock plus the offset
stored in the session's metadata), the device's sequence number kept. The order of messages in
the file is the order the bus published them (one FIFO from the tap to the file), which replay
and software-in-the-loop rely on. Chunks are small and the file is flushed after each batch, so
a crash leaves everything up to the last written chunk readable (``backend.recording.repair``
recovers it). When the process that owns the recorder dies without stopping it, the writer
sees its pipe close and finishes the file with what it received.

The writer reports what it wrote (and what it could not encode) every ``FLUSH_EVERY_S``; the
counters of both sides go into the file's metadata when the session stops.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing as mp
import pickle
import queue
import signal
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from types import FrameType
from typing import Any

log = logging.getLogger(__name__)

PROFILE = "needlebench"
CHUNK_BYTES = 256 * 1024  # what a crash can cost at most, besides the queue
FLUSH_EVERY_S = 0.25
SEQ_MASK = 0xFFFFFFFF  # MCAP's sequence is uint32
BATCH_MAX = 2000  # samples per pickle down the pipe
ORPHANED = "the recorder's owner ended without stopping the recording"


@dataclass
class TopicCounters:
    offered: int = 0
    written: int = 0
    sequence_gaps: int = 0  # samples missing between consecutive sequence numbers
    backpressure: int = 0  # offered while the queue was full: dropped here, counted
    # could not be pickled here or encoded there (the reason is logged once per topic)
    send_errors: int = 0
    write_errors: int = 0
    last_seq: int | None = field(default=None, repr=False)

    def as_dict(self) -> dict[str, int]:
        return {
            "offered": self.offered,
            "written": self.written,
            "sequence_gaps": self.sequence_gaps,
            "backpressure": self.backpressure,
            "errors": self.send_errors + self.write_errors,
        }


@dataclass(frozen=True)
class Attachment:
    name: str
    media_type: str
    data: bytes


@dataclass(frozen=True)
class _Opening:
    """What the writer process needs to open the session."""

    path: Path
    metadata: dict[str, str]
    attachments: tuple[Attachment, ...]
    epoch_offset_s: float
    started_s: float
    chunk_bytes: int
    flush_every_s: float


class SessionRecorder:
    def __init__(
        self,
        path: Path,
        metadata: Mapping[str, str],
        attachments: Sequence[Attachment] = (),
        clock: Callable[[], float] = time.monotonic,
        queue_size: int = 200_000,
        chunk_bytes: int = CHUNK_BYTES,
        epoch_offset_s: float | None = None,
    ) -> None:
        self.path = path
        self.clock = clock
        # log times on the epoch clock, so that the file means something outside this bench
        self.epoch_offset_s = time.time() - clock() if epoch_offset_s is None else epoch_offset_s
        self.counters: dict[str, TopicCounters] = {}
        self._queue: queue.Queue[tuple[str, Any, float | None] | None] = queue.Queue(
            maxsize=queue_size
        )
        self._lock = threading.Lock()  # counters: the loop offers, the web side reads
        path.parent.mkdir(parents=True, exist_ok=True)
        path.open("xb").close()  # never over a session that exists; the writer opens it
        self.started_s = clock()
        self._stopping = False
        self.stopped_s: float | None = None
        self.problem: str | None = None  # why the writer ended early, if it did
        self._reported: set[str] = set()
        self._metadata = {str(k): str(v) for k, v in metadata.items()}
        opening = _Opening(
            path,
            self._metadata,
            tuple(attachments),
            self.epoch_offset_s,
            self.started_s,
            chunk_bytes,
            FLUSH_EVERY_S,
        )
        ctx = mp.get_context("spawn")  # never fork a process that runs threads
        theirs, self._batches = ctx.Pipe(duplex=False)
        self._reports, reports_theirs = ctx.Pipe(duplex=False)
        self._process = ctx.Process(
            target=_write_session,
            args=(opening, theirs, reports_theirs),
            name=f"recorder {path.name}",
            daemon=True,
        )
        self._process.start()
        theirs.close()
        reports_theirs.close()
        self._final: threading.Event = threading.Event()
        self._listener = threading.Thread(target=self._listen, name="recorder-reports", daemon=True)
        self._listener.start()
        self._thread = threading.Thread(target=self._send, name="recorder", daemon=True)
        self._thread.start()

    @property
    def writer_pid(self) -> int | None:
        return self._process.pid

    # -- the loop's side ---------------------------------------------------------------
    def offer(self, topic: str, sample: Any) -> None:
        """Queue ``sample`` for writing; never blocks. Loop thread (or any one producer per
        topic)."""
        with self._lock:
            c = self.counters.get(topic)
            if c is None:
                c = self.counters[topic] = TopicCounters()
            c.offered += 1
            seq = getattr(sample, "seq", None)
            if isinstance(seq, int):
                if c.last_seq is not None and seq > c.last_seq + 1:
                    c.sequence_gaps += seq - c.last_seq - 1
                c.last_seq = seq
        if self._stopping:
            return
        host = None if hasattr(sample, "host_time_s") else self.clock()
        try:
            self._queue.put_nowait((topic, sample, host))
        except queue.Full:
            with self._lock:
                c.backpressure += 1

    def stats(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {t: c.as_dict() for t, c in self.counters.items()}

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    # -- the sender: queue -> pipe -----------------------------------------------------
    def _send(self) -> None:
        while True:
            try:
                first = self._queue.get(timeout=FLUSH_EVERY_S)
            except queue.Empty:
                if self._stopping or not self._process.is_alive():
                    break
                continue
            if first is None:
                break
            batch = [first]
            while len(batch) < BATCH_MAX:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    self._queue.put(None)  # seen after this batch
                    break
                batch.append(item)
            if not self._send_batch(batch):
                break
        self._drop_what_is_left()

    def _send_batch(self, batch: list[tuple[str, Any, float | None]]) -> bool:
        """Down the pipe; False when the writer is gone (the rest is then counted as
        back-pressure: it was offered and never written)."""
        try:
            data = pickle.dumps(("samples", batch), protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError):
            kept = [item for item in batch if self._picklable(item)]
            data = pickle.dumps(("samples", kept), protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self._batches.send_bytes(data)
        except (BrokenPipeError, OSError):
            self._count("backpressure", batch)
            return False
        return True

    def _picklable(self, item: tuple[str, Any, float | None]) -> bool:
        try:
            pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            self._count("send_errors", [item])
            self._report_once(item[0], f"cannot be sent to the writer: {exc}")
            return False
        return True

    def _count(self, what: str, items: list[tuple[str, Any, float | None]]) -> None:
        with self._lock:
            for topic, _sample, _host in items:
                c = self.counters[topic]
                setattr(c, what, getattr(c, what) + 1)

    def _report_once(self, topic: str, why: str) -> None:
        if topic not in self._reported:
            self._reported.add(topic)
            log.warning("recorder: %s: sample not recorded: %s", topic, why)

    def _drop_what_is_left(self) -> None:
        left: list[tuple[str, Any, float | None]] = []
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                left.append(item)
        self._count("backpressure", left)

    # -- the writer's reports ----------------------------------------------------------
    def _listen(self) -> None:
        while True:
            try:
                report = self._reports.recv()
            except (EOFError, OSError):  # the writer is gone
                if not self._stopping and self.problem is None:
                    self._process.join(1.0)
                    self.problem = (
                        f"the writer process ended unexpectedly (exit code "
                        f"{self._process.exitcode}): nothing more is recorded"
                    )
                    log.error("recorder %s: %s", self.path.name, self.problem)
                self._final.set()
                break
            with self._lock:
                for topic, n in report["written"].items():
                    self.counters.setdefault(topic, TopicCounters()).written = n
                for topic, (n, why) in report["errors"].items():
                    self.counters.setdefault(topic, TopicCounters()).write_errors = n
                    self._report_once(topic, why)
            if report.get("problem"):
                self.problem = report["problem"]
                log.error("recorder %s: %s", self.path.name, self.problem)
            if report.get("final"):
                self._final.set()

    # -- ending ------------------------------------------------------------------------
    def stop(self, notes: str = "", timeout_s: float = 600.0) -> dict[str, Any]:
        """Send what is queued, then the counters and the stop time; wait for the writer to
        close the file."""
        if self.stopped_s is not None:
            return self.summary()
        self._stopping = True
        self.stopped_s = self.clock()
        self._queue.put(None)
        self._thread.join()
        with self._lock:  # this side's counters: the writer adds what it wrote and could not
            counters = {
                t: {
                    "sequence_gaps": c.sequence_gaps,
                    "backpressure": c.backpressure,
                    "errors": c.send_errors,
                }
                for t, c in self.counters.items()
            }
        stop = {"notes": notes, "stopped_s": self.stopped_s, "counters": counters}
        with contextlib.suppress(BrokenPipeError, OSError):  # gone: its problem says why
            self._batches.send_bytes(pickle.dumps(("stop", stop)))
        self._final.wait(timeout_s)
        self._process.join(timeout_s)
        self._listener.join(1.0)
        self._batches.close()
        if self._process.exitcode not in (0, None) and self.problem is None:
            self.problem = f"the writer process ended with exit code {self._process.exitcode}"
        return self.summary()

    def summary(self) -> dict[str, Any]:
        end = self.stopped_s if self.stopped_s is not None else self.clock()
        return {
            "path": str(self.path),
            "duration_s": end - self.started_s,
            "topics": self.stats(),
            "queued": self.queued,
            "stopped": self.stopped_s is not None,
            "problem": self.problem,
            # what the file's head says, before the writer has written it
            "metadata": self._metadata,
            "start_time_epoch_s": self.started_s + self.epoch_offset_s,
        }


# -- the writer process ----------------------------------------------------------------
_terminated = threading.Event()


def _on_sigterm(_signum: int, _frame: FrameType | None) -> None:
    _terminated.set()  # seen between batches: never in the middle of a record


class _SessionWriter:
    """The writer process's side: samples in, MCAP out."""

    def __init__(self, opening: _Opening, reports: Connection) -> None:
        from mcap.writer import CompressionType, Writer

        from backend.recording.encode import encode

        self.encode = encode
        self.opening = opening
        self.reports = reports
        self.epoch_offset_s = opening.epoch_offset_s
        self.offset_ns = round(opening.epoch_offset_s * 1e9)
        self.file = opening.path.open("r+b")
        self.writer = Writer(
            self.file, chunk_size=opening.chunk_bytes, compression=CompressionType.ZSTD
        )
        self.writer.start(profile=PROFILE, library="needlebench")
        self.channels: dict[str, int] = {}
        self.schemas: dict[str, int] = {}
        self.written: dict[str, int] = {}
        self.errors: dict[str, tuple[int, str]] = {}
        self.writer.add_metadata(
            "session",
            {
                **opening.metadata,
                "start_time_epoch_s": f"{opening.started_s + self.epoch_offset_s:.6f}",
                "clock_offset_s": f"{self.epoch_offset_s:.9f}",
            },
        )
        now_ns = self.ns(opening.started_s)
        for a in opening.attachments:
            self.writer.add_attachment(now_ns, now_ns, a.name, a.media_type, a.data)
        self.file.flush()

    def ns(self, t_s: float) -> int:
        # in integers: the epoch's 1.8e18 ns would round a float sum to a quarter microsecond
        return max(0, round(t_s * 1e9) + self.offset_ns)

    def write(self, topic: str, sample: Any, offered_s: float | None) -> None:
        try:
            enc = self.encode(sample, frame_id=topic)
        except Exception as exc:  # whatever a sample does to the encoder, it costs that sample
            n, _why = self.errors.get(topic, (0, ""))
            self.errors[topic] = (n + 1, str(exc))
            return
        channel = self.channels.get(topic)
        if channel is None:
            schema = self.schemas.get(enc.schema_name)
            if schema is None:
                schema = self.writer.register_schema(
                    enc.schema_name, "jsonschema", json.dumps(enc.schema).encode()
                )
                self.schemas[enc.schema_name] = schema
            channel = self.writer.register_channel(topic, "json", schema)
            self.channels[topic] = channel
        host = float(offered_s if offered_s is not None else sample.host_time_s)
        device = getattr(sample, "device_time_s", None)
        self.writer.add_message(
            channel,
            log_time=self.ns(host),
            data=enc.data,
            publish_time=self.ns(device if device is not None else host),
            sequence=int(getattr(sample, "seq", 0)) & SEQ_MASK,
        )
        self.written[topic] = self.written.get(topic, 0) + 1

    def report(self, **extra: Any) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):  # an owner that is gone hears nothing
            self.reports.send({"written": dict(self.written), "errors": dict(self.errors), **extra})

    def finish(self, notes: str, stopped_s: float | None, counters: dict[str, Any]) -> None:
        topics = set(counters) | set(self.written) | set(self.errors)
        drops = {}
        for topic in sorted(topics):
            c = counters.get(topic, {})
            drops[topic] = json.dumps(
                {
                    "sequence_gaps": c.get("sequence_gaps", 0),
                    "backpressure": c.get("backpressure", 0),
                    "errors": c.get("errors", 0) + self.errors.get(topic, (0, ""))[0],
                    "written": self.written.get(topic, 0),
                }
            )
        self.writer.add_metadata("drops", drops)
        end = {"notes": notes}
        if stopped_s is not None:
            end["stop_time_epoch_s"] = f"{stopped_s + self.epoch_offset_s:.6f}"
            end["duration_s"] = f"{stopped_s - self.opening.started_s:.6f}"
        self.writer.add_metadata("session_end", end)
        self.writer.finish()
        self.file.close()


def _write_session(opening: _Opening, batches: Connection, reports: Connection) -> None:
    """The writer process: until the owner says stop, or its pipe closes (it died), or a
    SIGTERM (its interpreter is exiting without having stopped the recording)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the owner's Ctrl-C is the owner's to handle
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        w = _SessionWriter(opening, reports)
    except Exception as exc:
        reports.send({"written": {}, "errors": {}, "problem": f"cannot write: {exc}",
                      "final": True})  # fmt: skip
        return
    notes, stopped_s, counters = ORPHANED, None, {}
    last_flush = time.monotonic()
    try:
        while not _terminated.is_set():
            if not batches.poll(opening.flush_every_s):
                w.file.flush()
                w.report()
                last_flush = time.monotonic()
                continue
            try:
                kind, body = pickle.loads(batches.recv_bytes())
            except (EOFError, OSError):  # the owner is gone (mid-batch, perhaps: that batch too)
                break
            if kind == "stop":
                notes, stopped_s, counters = body["notes"], body["stopped_s"], body["counters"]
                break
            for topic, sample, offered_s in body:
                w.write(topic, sample, offered_s)
            if time.monotonic() - last_flush >= opening.flush_every_s:
                w.file.flush()
                w.report()
                last_flush = time.monotonic()
    except Exception as exc:  # a bug or a full disk: finish what can be finished, say why
        notes = f"the writer failed: {exc!r}"
        w.report(problem=notes)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        w.finish(notes, stopped_s, counters)
    except Exception as exc:
        w.report(problem=f"could not finish the file: {exc!r}", final=True)
        return
    w.report(final=True)
