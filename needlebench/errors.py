"""The client's exception tree. Every error says what was asked (method and path), of which
bench, and why it failed, in words a script's user can act on.

BenchError                      base of every error the client raises on purpose
├── BenchUnreachableError            no answer: refused, timed out, the connection dropped
├── BadResponseError                 an answer the client cannot read (not JSON, not the contract)
├── BenchHTTPError              the server said no (4xx/5xx): ``status_code`` and ``detail``
│   ├── UnauthorizedError            401/403: no token, a wrong one, or a role that may not do this
│   ├── NotFoundError                404
│   ├── ConflictError                409: not allowed in the bench's or the engine's present state
│   └── InvalidRequestError          422: the body was refused; ``problems`` lists why
│       └── PlanRejectedError        422 for a plan: ``report`` is the bench's PlanReport
├── PlanInputError              a plan the client cannot read or send (file, YAML, JSON)
├── EngineHaltedError                the engine is halted (an earlier run aborted): nothing queued
├── RunFailedError                   a run ended aborted or failed: its error and interlock
└── RunTimeoutError                  a run did not end within the caller's timeout (it goes on)

The names are the client's own: ``hardware.errors.BenchError`` is the bench's device tree, on
the server's side of the API.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from backend.plans import PlanReport
    from needlebench.models import Interlock, RunStatus

MAX_BODY_ECHO = 300  # characters of a non-JSON error body quoted in a message


class BenchError(Exception):
    """Base of every error the client raises on purpose."""

    def __init__(self, message: str) -> None:
        self.message = message
        super().__init__(message)


class BenchUnreachableError(BenchError):
    """The request got no answer (connection refused, timed out, dropped). A command that timed
    out may still have been carried out: read the state back before repeating it."""

    def __init__(self, method: str, url: str, reason: str) -> None:
        self.method, self.url, self.reason = method, url, reason
        super().__init__(f"{method} {url}: no answer from the bench ({reason})")


class BadResponseError(BenchError):
    """The bench answered, but not with what the API's contract promises."""

    def __init__(self, method: str, path: str, reason: str) -> None:
        self.method, self.path, self.reason = method, path, reason
        super().__init__(f"{method} {path}: unexpected answer from the bench: {reason}")


class BenchHTTPError(BenchError):
    """The server refused the request: its status code and its ``detail`` as sent."""

    def __init__(self, method: str, path: str, status_code: int, detail: Any) -> None:
        self.method, self.path = method, path
        self.status_code, self.detail = status_code, detail
        super().__init__(f"{method} {path} -> {status_code}: {self.explain()}")

    def explain(self) -> str:
        """The server's reason in one line (a validation error's locations included)."""
        return describe_detail(self.detail)


class UnauthorizedError(BenchHTTPError):
    """401 (no token or a wrong one) or 403 (the token's role may not do this)."""


class NotFoundError(BenchHTTPError):
    """404: no such resource (or no such device on this bench)."""


class ConflictError(BenchHTTPError):
    """409: not allowed in the present state; the detail names the state."""


class InvalidRequestError(BenchHTTPError):
    """422: the body was refused. ``problems``: one line per fault, ``where: why``."""

    @property
    def problems(self) -> list[str]:
        return detail_lines(self.detail)


class PlanRejectedError(InvalidRequestError):
    """422 for a plan: ``report`` holds every problem, with its path (and its line, when the
    plan came from a YAML file the client read)."""

    def __init__(
        self,
        method: str,
        path: str,
        status_code: int,
        detail: Any,
        report: PlanReport,
        source: str | None = None,
    ) -> None:
        self.report, self.source = report, source
        super().__init__(method, path, status_code, detail)

    @property
    def problems(self) -> list[str]:
        return [_problem_line(p.path, p.line, p.message, self.source) for p in self.report.problems]

    def explain(self) -> str:
        head = self.detail.get("message") if isinstance(self.detail, dict) else None
        lines = self.problems
        count = f"{len(lines)} problem{'s' if len(lines) != 1 else ''}"
        of = f" ({self.source})" if self.source else ""
        body = "".join(f"\n  - {line}" for line in lines)
        return f"{head or 'the plan is invalid'}{of}: {count}{body}"

    def with_source(self, source: str, report: PlanReport) -> PlanRejectedError:
        """The same refusal, naming the plan's file, with its problems' lines filled in."""
        return PlanRejectedError(
            self.method, self.path, self.status_code, self.detail, report, source
        )


class PlanInputError(BenchError):
    """A plan the client cannot read (no such file, not YAML/JSON) or cannot send as JSON."""


class EngineHaltedError(BenchError):
    """The run engine is halted (a run aborted or failed; the bench is safe): a new plan is not
    queued behind it. Look at why (``engine()``), then ``reset_engine()``."""

    def __init__(self, interlock: Interlock | None, run_id: str | None) -> None:
        self.interlock, self.run_id = interlock, run_id
        why = f" by interlock {interlock.name}: {interlock.reason}" if interlock else ""
        after = f" after run {run_id}" if run_id else ""
        super().__init__(
            f"the run engine is halted{after}{why}; nothing was queued: see why, then "
            "reset_engine()"
        )


class RunFailedError(BenchError):
    """The run ended ``aborted`` or ``failed``: ``run`` is its last status (results up to the
    end included), ``interlock`` the one that tripped, if one did. The engine is halted and the
    bench safe; ``reset_engine()`` returns it to idle."""

    def __init__(self, run: RunStatus, interlock: Interlock | None) -> None:
        self.run, self.interlock = run, interlock
        why = run.error or "no reason given"
        trip = f"; interlock {interlock.name}: {interlock.reason}" if interlock else ""
        step = f" at {run.current_step.path} ({run.current_step.kind})" if run.current_step else ""
        done = f"{run.progress.step_index}/{run.progress.step_count} steps"
        super().__init__(
            f"run {run.id} ({run.plan_name!r}) {run.outcome}{step} after {done}: {why}{trip}"
        )


class RunTimeoutError(BenchError):
    """The run did not end within the caller's ``timeout_s``. It goes on on the bench: abort it
    (``abort_run()``) if it must not."""

    def __init__(self, what: str, timeout_s: float, run: RunStatus | None) -> None:
        self.run = run
        where = ""
        if run is not None:
            where = f" (run {run.id} is {run.state}, step {run.progress.step_index}"
            where += f"/{run.progress.step_count})"
        super().__init__(f"{what} did not finish within {timeout_s:g} s{where}; it goes on")


def _problem_line(path: str, line: int | None, message: str, source: str | None) -> str:
    at = f"{source or 'line'}:{line} " if line is not None else ""
    return f"{at}{path or '(the plan)'}: {message}"


def detail_lines(detail: Any) -> list[str]:
    """FastAPI's ``detail``: a string, or a list of ``{loc, msg}`` (one line each)."""
    if isinstance(detail, list):
        out = []
        for item in detail:
            if isinstance(item, dict) and "msg" in item:
                loc = ".".join(str(p) for p in item.get("loc") or ())
                out.append(f"{loc}: {item['msg']}" if loc else str(item["msg"]))
            else:
                out.append(str(item))
        return out
    if isinstance(detail, dict) and "message" in detail:
        return [str(detail["message"])]
    return [str(detail)]


def describe_detail(detail: Any) -> str:
    text = "; ".join(detail_lines(detail))
    return text if len(text) <= 4 * MAX_BODY_ECHO else text[: 4 * MAX_BODY_ECHO] + "..."
