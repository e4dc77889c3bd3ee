"""The bench over its REST API, for scripted experiments (issue 9): ``Bench`` (sync, on
``httpx.Client``) and ``AsyncBench`` (``httpx.AsyncClient``), with the same methods.

    from needlebench import Bench

    with Bench("http://127.0.0.1:8000") as bench:
        bench.hold(10.0)                      # bend to 10 deg and stay there
        with bench.record("trial-1") as rec:  # a recorded session, stopped on leaving
            rec.mark("puncture")
        result = bench.run_plan("examples/plans/hold.yaml", progress=print)
        print(result.rows("hold"))

Every request and every flow of requests (queue a plan, start it, follow it to its end) is
written once, in ``needlebench.calls``; the two classes only carry them out, blocking or
awaiting. Errors are ``needlebench.errors`` exceptions: the server's refusals with their status
code and detail, a plan's problems listed, a failed run with its error and interlock.

Nothing is retried: a command that timed out may have been carried out, so the error says so
and the script decides. Runs are followed by polling ``GET /api/runs/{id}`` every ``poll_s``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Iterator, Sequence
from contextlib import asynccontextmanager, contextmanager
from typing import Any, Literal, TypeVar, overload

import httpx

from backend.plans import PlanReport
from needlebench import calls
from needlebench.calls import Deadline, Flow, ProgressCallback, Request, Sleep
from needlebench.errors import BenchError, BenchUnreachableError
from needlebench.models import (
    BenchStatus,
    CommandResult,
    EngineStatus,
    EventMark,
    QueueItem,
    QueueState,
    RecordingInfo,
    RecordingList,
    RunList,
    RunResult,
    RunStatus,
    Shape,
    Submission,
)
from needlebench.plan_input import PlanLike, plan_body

T = TypeVar("T")

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT_S = 10.0  # one request; runs are waited for by polling, not by one request
DEFAULT_POLL_S = 0.2  # a run's progress: 5 reads a second are light for the server


def _headers(token: str | None) -> dict[str, str]:
    return {} if token is None else {"Authorization": f"Bearer {token}"}


def _transport_error(
    request: Request, base_url: str, exc: httpx.HTTPError
) -> BenchUnreachableError:
    reason = "timed out (the command may still have been carried out)"
    if not isinstance(exc, httpx.TimeoutException):
        reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return BenchUnreachableError(request.method, f"{base_url.rstrip('/')}{request.path}", reason)


def _reference(waveform: str, **fields: Any) -> dict[str, Any]:
    if fields.get("points") is not None:
        fields["points"] = [list(p) for p in fields["points"]]
    return calls.reference_body(waveform, fields)


class Bench:
    """A bench server, from a script. ``token``: sent as ``Authorization: Bearer``;
    ``timeout_s``: per request; ``poll_s``: how often a run's status is read while waiting.
    Use it as a context manager (or call ``close()``) to release its connections."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        token: str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        poll_s: float = DEFAULT_POLL_S,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.url, self.poll_s = url, poll_s
        self._http = httpx.Client(
            base_url=url, headers=_headers(token), timeout=timeout_s, transport=transport
        )

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _drive(self, flow: Flow[T]) -> T:
        """Carry a flow out: its requests over HTTP, its sleeps on this thread."""
        reply: Any = None
        error: BenchError | None = None
        while True:
            try:
                step = flow.send(reply) if error is None else flow.throw(error)
            except StopIteration as done:
                return done.value
            reply, error = None, None
            if isinstance(step, Sleep):
                time.sleep(step.seconds)
                continue
            try:
                reply = self._send(step)
            except BenchError as exc:
                error = exc

    def _send(self, request: Request) -> Any:
        timeout: Any = httpx.USE_CLIENT_DEFAULT if request.timeout_s is None else request.timeout_s
        try:
            response = self._http.request(
                request.method, request.path, json=request.body, timeout=timeout
            )
        except httpx.HTTPError as exc:
            raise _transport_error(request, self.url, exc) from None
        return calls.decode(request, response)

    # -- the controller ------------------------------------------------------------------
    def status(self) -> BenchStatus:
        """The controller's state, reference, measured bend and limits."""
        return self._drive(calls.status())

    def set_reference(
        self,
        waveform: str = "constant",
        *,
        amplitude_deg: float | None = None,
        period_s: float | None = None,
        offset_deg: float | None = None,
        cycles: int | None = None,
        chirp_start_hz: float | None = None,
        chirp_end_hz: float | None = None,
        chirp_method: str | None = None,
        points: Sequence[tuple[float, float]] | None = None,
    ) -> CommandResult:
        """Follow a reference (constant, step, sine, triangle, chirp, csv ``points`` of
        (time s, angle deg)); fields left out take the server's defaults. From idle this enables
        the drives and closes the loop. Beyond the bench's bend limit: ``InvalidRequestError``."""
        return self._drive(
            calls.set_reference(
                _reference(
                    waveform,
                    amplitude_deg=amplitude_deg,
                    period_s=period_s,
                    offset_deg=offset_deg,
                    cycles=cycles,
                    chirp_start_hz=chirp_start_hz,
                    chirp_end_hz=chirp_end_hz,
                    chirp_method=chirp_method,
                    points=points,
                )
            )
        )

    def hold(self, angle_deg: float) -> CommandResult:
        """Bend to ``angle_deg`` and stay there (a constant reference)."""
        return self.set_reference("constant", offset_deg=angle_deg)

    def stop(self) -> CommandResult:
        """Stop following the reference; the drives hold the present position."""
        return self._drive(calls.controller_command("stop"))

    def reset(self) -> CommandResult:
        """Clear a fault or an e-stop: back to idle."""
        return self._drive(calls.controller_command("reset"))

    def estop(self) -> CommandResult:
        """Emergency stop: the drives lose power within one control period; latched."""
        return self._drive(calls.estop())

    def shape(self, estimator: str | None = None) -> Shape:
        """The latest live needle shape (``NotFoundError``: no FBG estimator of that name)."""
        return self._drive(calls.shape(estimator))

    # -- recordings ----------------------------------------------------------------------
    @contextmanager
    def record(
        self, name: str | None = None, notes: str = "", operator: str = ""
    ) -> Iterator[Recording]:
        """Record a session while the block runs; it is stopped on leaving, an error too (the
        error goes on, with a note if the stop failed as well)."""
        rec = Recording(self, self._drive(calls.recording_start(name, notes, operator)))
        try:
            yield rec
        except BaseException as exc:
            try:
                rec.stop()
            except BenchError as stop_error:
                exc.add_note(f"and the recording {rec.id} could not be stopped: {stop_error}")
            raise
        rec.stop()

    def recordings(self) -> RecordingList:
        return self._drive(calls.recordings())

    # -- plans, the queue, runs ----------------------------------------------------------
    def validate(self, plan: PlanLike) -> PlanReport:
        """The bench's verdict on a plan (every problem, with file lines for a YAML file);
        nothing moves. An invalid plan is a report with ``ok`` False, not an error."""
        return self._drive(calls.validate(plan_body(plan)))

    def queue(self, plan: PlanLike) -> QueueItem:
        """Add a plan to the engine's queue (``PlanRejectedError`` if invalid); not started."""
        return self._drive(calls.queue(plan_body(plan)))

    def queue_state(self) -> QueueState:
        return self._drive(calls.queue_state())

    def unqueue(self, item_id: str) -> QueueItem:
        return self._drive(calls.unqueue(item_id))

    @overload
    def run_plan(
        self,
        plan: PlanLike,
        wait: Literal[True] = True,
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
    ) -> RunResult: ...

    @overload
    def run_plan(
        self,
        plan: PlanLike,
        wait: Literal[False],
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
    ) -> Submission: ...

    def run_plan(
        self,
        plan: PlanLike,
        wait: bool = True,
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
    ) -> RunResult | Submission:
        """Queue ``plan``, start the engine if it is idle, and (``wait``) follow the run to its
        end: ``progress(RunStatus)`` on every change, the ``RunResult`` when it completes or is
        stopped, ``RunFailedError`` when it aborts or fails, ``RunTimeoutError`` after ``timeout_s``
        (queueing and waiting included; the run goes on). Without ``wait``: the
        ``Submission`` (``wait_run`` follows it later)."""
        body, deadline = plan_body(plan), Deadline(timeout_s)
        if not wait:
            return self._drive(calls.submit(body, deadline, self.poll_s, wait=False))
        return self._drive(calls.run_plan(body, progress, deadline, self.poll_s))

    def wait_run(
        self,
        run_id: str,
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
    ) -> RunResult:
        """Follow a started run to its end, as ``run_plan`` does."""
        return self._drive(calls.wait_run(run_id, progress, Deadline(timeout_s), self.poll_s))

    def runs(self) -> RunList:
        return self._drive(calls.runs())

    def run(self, run_id: str) -> RunStatus:
        return self._drive(calls.run(run_id))

    def engine(self) -> EngineStatus:
        return self.runs().engine

    def pause_run(self, immediate: bool = False) -> EngineStatus:
        """Pause at the next step boundary, or ``immediate``ly (the axes hold)."""
        return self._drive(calls.engine_command("pause", {"immediate": immediate}))

    def resume_run(self) -> EngineStatus:
        return self._drive(calls.engine_command("resume"))

    def stop_run(self) -> EngineStatus:
        """Finish the present step, then make the bench safe; the queue does not go on."""
        return self._drive(calls.engine_command("stop"))

    def abort_run(self, reason: str = "") -> EngineStatus:
        """Make the bench safe now; the engine is halted until ``reset_engine()``."""
        return self._drive(calls.engine_command("abort", {"reason": reason}))

    def confirm(self, run_id: str | None = None) -> EngineStatus:
        """Answer a ``wait_operator`` step's prompt."""
        body = None if run_id is None else {"run_id": run_id}
        return self._drive(calls.engine_command("confirm", body))

    def reset_engine(self) -> EngineStatus:
        """From halted back to idle."""
        return self._drive(calls.engine_command("reset"))


class Recording:
    """A session being recorded (``Bench.record``): mark events in it; stopped on leaving."""

    def __init__(self, bench: Bench, info: RecordingInfo) -> None:
        self._bench, self.info = bench, info
        self.stopped: RecordingInfo | None = None

    @property
    def id(self) -> str:
        return self.info.id

    def mark(self, label: str, note: str = "") -> EventMark:
        """An event on the session's ``events`` channel, at the bench's time."""
        return self._bench._drive(calls.recording_mark(self.id, label, note))

    def stop(self, notes: str = "") -> RecordingInfo:
        """Stop (once; later calls give the same answer): the finished session."""
        if self.stopped is None:
            self.stopped = self._bench._drive(calls.recording_stop(self.id, notes))
        return self.stopped


class AsyncBench:
    """``Bench`` for asyncio: the same methods, awaited (``async with AsyncBench(url)``)."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        token: str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        poll_s: float = DEFAULT_POLL_S,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        self.url, self.poll_s = url, poll_s
        self._http = httpx.AsyncClient(
            base_url=url, headers=_headers(token), timeout=timeout_s, transport=transport
        )

    async def __aenter__(self) -> AsyncBench:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _drive(self, flow: Flow[T]) -> T:
        reply: Any = None
        error: BenchError | None = None
        while True:
            try:
                step = flow.send(reply) if error is None else flow.throw(error)
            except StopIteration as done:
                return done.value
            reply, error = None, None
            if isinstance(step, Sleep):
                await asyncio.sleep(step.seconds)
                continue
            try:
                reply = await self._send(step)
            except BenchError as exc:
                error = exc

    async def _send(self, request: Request) -> Any:
        timeout: Any = httpx.USE_CLIENT_DEFAULT if request.timeout_s is None else request.timeout_s
        try:
            response = await self._http.request(
                request.method, request.path, json=request.body, timeout=timeout
            )
        except httpx.HTTPError as exc:
            raise _transport_error(request, self.url, exc) from None
        return calls.decode(request, response)

    async def status(self) -> BenchStatus:
        return await self._drive(calls.status())

    async def set_reference(
        self,
        waveform: str = "constant",
        *,
        amplitude_deg: float | None = None,
        period_s: float | None = None,
        offset_deg: float | None = None,
        cycles: int | None = None,
        chirp_start_hz: float | None = None,
        chirp_end_hz: float | None = None,
        chirp_method: str | None = None,
        points: Sequence[tuple[float, float]] | None = None,
    ) -> CommandResult:
        return await self._drive(
            calls.set_reference(
                _reference(
                    waveform,
                    amplitude_deg=amplitude_deg,
                    period_s=period_s,
                    offset_deg=offset_deg,
                    cycles=cycles,
                    chirp_start_hz=chirp_start_hz,
                    chirp_end_hz=chirp_end_hz,
                    chirp_method=chirp_method,
                    points=points,
                )
            )
        )

    async def hold(self, angle_deg: float) -> CommandResult:
        return await self.set_reference("constant", offset_deg=angle_deg)

    async def stop(self) -> CommandResult:
        return await self._drive(calls.controller_command("stop"))

    async def reset(self) -> CommandResult:
        return await self._drive(calls.controller_command("reset"))

    async def estop(self) -> CommandResult:
        return await self._drive(calls.estop())

    async def shape(self, estimator: str | None = None) -> Shape:
        return await self._drive(calls.shape(estimator))

    @asynccontextmanager
    async def record(
        self, name: str | None = None, notes: str = "", operator: str = ""
    ) -> AsyncIterator[AsyncRecording]:
        rec = AsyncRecording(self, await self._drive(calls.recording_start(name, notes, operator)))
        try:
            yield rec
        except BaseException as exc:
            try:
                await rec.stop()
            except BenchError as stop_error:
                exc.add_note(f"and the recording {rec.id} could not be stopped: {stop_error}")
            raise
        await rec.stop()

    async def recordings(self) -> RecordingList:
        return await self._drive(calls.recordings())

    async def validate(self, plan: PlanLike) -> PlanReport:
        return await self._drive(calls.validate(plan_body(plan)))

    async def queue(self, plan: PlanLike) -> QueueItem:
        return await self._drive(calls.queue(plan_body(plan)))

    async def queue_state(self) -> QueueState:
        return await self._drive(calls.queue_state())

    async def unqueue(self, item_id: str) -> QueueItem:
        return await self._drive(calls.unqueue(item_id))

    @overload
    async def run_plan(
        self,
        plan: PlanLike,
        wait: Literal[True] = True,
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
    ) -> RunResult: ...

    @overload
    async def run_plan(
        self,
        plan: PlanLike,
        wait: Literal[False],
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
    ) -> Submission: ...

    async def run_plan(
        self,
        plan: PlanLike,
        wait: bool = True,
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
    ) -> RunResult | Submission:
        body, deadline = plan_body(plan), Deadline(timeout_s)
        if not wait:
            return await self._drive(calls.submit(body, deadline, self.poll_s, wait=False))
        return await self._drive(calls.run_plan(body, progress, deadline, self.poll_s))

    async def wait_run(
        self,
        run_id: str,
        progress: ProgressCallback | None = None,
        timeout_s: float | None = None,
    ) -> RunResult:
        return await self._drive(calls.wait_run(run_id, progress, Deadline(timeout_s), self.poll_s))

    async def runs(self) -> RunList:
        return await self._drive(calls.runs())

    async def run(self, run_id: str) -> RunStatus:
        return await self._drive(calls.run(run_id))

    async def engine(self) -> EngineStatus:
        return (await self.runs()).engine

    async def pause_run(self, immediate: bool = False) -> EngineStatus:
        return await self._drive(calls.engine_command("pause", {"immediate": immediate}))

    async def resume_run(self) -> EngineStatus:
        return await self._drive(calls.engine_command("resume"))

    async def stop_run(self) -> EngineStatus:
        return await self._drive(calls.engine_command("stop"))

    async def abort_run(self, reason: str = "") -> EngineStatus:
        return await self._drive(calls.engine_command("abort", {"reason": reason}))

    async def confirm(self, run_id: str | None = None) -> EngineStatus:
        body = None if run_id is None else {"run_id": run_id}
        return await self._drive(calls.engine_command("confirm", body))

    async def reset_engine(self) -> EngineStatus:
        return await self._drive(calls.engine_command("reset"))


class AsyncRecording:
    """``Recording`` for ``AsyncBench.record``."""

    def __init__(self, bench: AsyncBench, info: RecordingInfo) -> None:
        self._bench, self.info = bench, info
        self.stopped: RecordingInfo | None = None

    @property
    def id(self) -> str:
        return self.info.id

    async def mark(self, label: str, note: str = "") -> EventMark:
        return await self._bench._drive(calls.recording_mark(self.id, label, note))

    async def stop(self, notes: str = "") -> RecordingInfo:
        if self.stopped is None:
            self.stopped = await self._bench._drive(calls.recording_stop(self.id, notes))
        return self.stopped
