"""The control lock: one client (a browser, a script) controls the bench at a time, the others
watch. Its holder keeps it with heartbeats; when they lapse the lock is dropped and the
watchdog (``backend.api.access``) halts motion, because a silent holder may be a closed laptop
in the middle of a sweep.

The holder is told apart from others by a lease (a random string handed out on acquire, sent
back in the ``X-Control-Lease`` header) together with the identity that took it, so two tabs
sharing one token, or everyone on an open loopback server, are still different clients.
Nobody needs the lock to act while nobody holds it.

Everything here runs on the web process's event loop, so it needs no locking of its own.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from backend.api.access_policy import Identity, Role


@dataclass(frozen=True)
class Holder:
    client: str
    who: str
    role: Role
    lease: str = field(repr=False)
    acquired_at_epoch_s: float
    beat_mono_s: float  # monotonic time of the last heartbeat

    def public(self, now_mono_s: float, timeout_s: float) -> dict[str, Any]:
        age = now_mono_s - self.beat_mono_s
        return {
            "client": self.client,
            "who": self.who,
            "role": self.role.label,
            "acquired_at_epoch_s": self.acquired_at_epoch_s,
            "heartbeat_age_s": round(age, 3),
            "expires_in_s": round(max(0.0, timeout_s - age), 3),
        }


@dataclass
class Lapse:
    """A holder whose heartbeat lapsed, and what the halt it triggered came to."""

    client: str
    who: str
    at_epoch_s: float
    halt: dict[str, Any] = field(default_factory=lambda: {"sent": False, "ok": None})


class LockRefusedError(Exception):
    """The request conflicts with the lock: ``status`` 423 (someone else holds it) or 409 (the
    caller does not hold it), ``detail`` says who does."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


class ControlLock:
    def __init__(
        self,
        timeout_s: float,
        mono: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.timeout_s = timeout_s
        self._mono = mono
        self._wall = wall
        self.holder: Holder | None = None
        self.last_lapse: Lapse | None = None
        self.lapses = 0

    # -- questions -----------------------------------------------------------------------
    def holds(self, identity: Identity, lease: str | None) -> bool:
        h = self.holder
        return (
            h is not None
            and lease is not None
            and secrets.compare_digest(h.lease, lease)
            and h.who == identity.name
        )

    def blocks(self, identity: Identity, lease: str | None) -> bool:
        """Someone other than this client holds the lock."""
        return self.holder is not None and not self.holds(identity, lease)

    def held_by(self) -> str:
        h = self.holder
        if h is None:
            return "nobody"
        age = self._mono() - h.beat_mono_s
        return f"{h.client!r} (token {h.who}, {h.role.label}, last heartbeat {age:.1f} s ago)"

    def status(self, identity: Identity | None, lease: str | None) -> dict[str, Any]:
        now = self._mono()
        h = self.holder
        return {
            "held": h is not None,
            "holder": None if h is None else h.public(now, self.timeout_s),
            "you_hold": identity is not None and self.holds(identity, lease),
            "timeout_s": self.timeout_s,
            "lapses": self.lapses,
            "last_lapse": None if self.last_lapse is None else vars(self.last_lapse).copy(),
        }

    # -- verbs -------------------------------------------------------------------------------
    def acquire(
        self, identity: Identity, client: str, lease: str | None, takeover: bool
    ) -> tuple[Holder, Holder | None]:
        """Take the lock (again, for its holder: a heartbeat) and answer the new holder and
        the one it was taken from. Only an admin takes it over from someone else."""
        previous = self.holder
        if previous is not None and self.holds(identity, lease):
            self.holder = replace(previous, client=client, beat_mono_s=self._mono())
            return self.holder, None
        if previous is not None and not takeover:
            raise LockRefusedError(
                423,
                f"the control lock is held by {self.held_by()}: watch, or ask them (or an "
                "admin, with takeover) to release it",
            )
        if previous is not None and identity.role < Role.ADMIN:
            raise LockRefusedError(
                403,
                f"taking the control lock over needs the admin role; {identity.name} has "
                f"{identity.role.label}",
            )
        self.holder = Holder(
            client=client,
            who=identity.name,
            role=identity.role,
            lease=secrets.token_urlsafe(18),
            acquired_at_epoch_s=self._wall(),
            beat_mono_s=self._mono(),
        )
        return self.holder, previous

    def heartbeat(self, identity: Identity, lease: str | None) -> Holder:
        self._require_holder(identity, lease)
        assert self.holder is not None
        self.holder = replace(self.holder, beat_mono_s=self._mono())
        return self.holder

    def touch(self, identity: Identity, lease: str | None) -> None:
        """A control request from the holder counts as a heartbeat."""
        if self.holder is not None and self.holds(identity, lease):
            self.holder = replace(self.holder, beat_mono_s=self._mono())

    def release(self, identity: Identity, lease: str | None, force: bool) -> Holder:
        if force and self.holder is not None and not self.holds(identity, lease):
            if identity.role < Role.ADMIN:
                raise LockRefusedError(
                    403,
                    f"releasing someone else's control lock needs the admin role; "
                    f"{identity.name} has {identity.role.label}",
                )
        else:
            self._require_holder(identity, lease)
        assert self.holder is not None
        released, self.holder = self.holder, None
        return released

    def expire(self) -> Holder | None:
        """Drop a holder whose heartbeat lapsed and answer it (the watchdog then halts)."""
        h = self.holder
        if h is None or self._mono() - h.beat_mono_s <= self.timeout_s:
            return None
        self.holder = None
        self.lapses += 1
        self.last_lapse = Lapse(h.client, h.who, self._wall())
        return h

    def _require_holder(self, identity: Identity, lease: str | None) -> None:
        if self.holder is None:
            lapsed = ""
            if self.last_lapse is not None:
                lapsed = f" (the last holder, {self.last_lapse.client!r}, lapsed)"
            raise LockRefusedError(409, f"nobody holds the control lock{lapsed}: acquire it first")
        if not self.holds(identity, lease):
            raise LockRefusedError(
                423, f"the control lock is held by {self.held_by()}, not by this client"
            )
