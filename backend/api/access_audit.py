"""The audit log: one JSON line per mutating request (who, what, when, outcome) and per control
lock event, under the bench's data directory.

Who is a token's name (never the token), the role and the remote address; what is the method,
the path, the body's size and SHA-256 and its first bytes; when is epoch seconds and ISO 8601
UTC; the outcome is the status code. A line is appended and flushed per event (a few tens of
microseconds, on the event loop) so a crash loses nothing; a failing disk is logged once and
never fails the request. Past ``max_bytes`` the file moves to ``.1`` (one generation kept).
"""

from __future__ import annotations

import json
import logging
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

MAX_BYTES = 64 * 1024 * 1024
BODY_PREVIEW_BYTES = 240


def stamp(epoch_s: float) -> dict[str, Any]:
    iso = datetime.fromtimestamp(epoch_s, UTC).isoformat(timespec="milliseconds")
    return {"t_epoch_s": round(epoch_s, 6), "t_iso": iso.replace("+00:00", "Z")}


class AuditLog:
    def __init__(self, path: Path, max_bytes: int = MAX_BYTES) -> None:
        self.path = path
        self.max_bytes = max_bytes
        self.written = 0
        self._failed = False

    def write(self, kind: str, record: dict[str, Any], epoch_s: float | None = None) -> None:
        line = json.dumps(
            {**stamp(time.time() if epoch_s is None else epoch_s), "kind": kind, **record},
            separators=(",", ":"),
            default=str,
        )
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._rotate()
            with self.path.open("a", encoding="utf-8") as f:
                f.write(line + "\n")
            self.written += 1
            self._failed = False
        except OSError as exc:
            if not self._failed:
                log.error(
                    "audit log %s: cannot write (%s); requests go on unlogged", self.path, exc
                )
            self._failed = True

    def _rotate(self) -> None:
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return
        if size >= self.max_bytes:
            self.path.replace(self.path.with_name(self.path.name + ".1"))


def body_preview(body: bytes, content_type: str) -> str | None:
    """The body's first bytes as text, for JSON and text bodies only (a binary upload is
    summed, not shown)."""
    if not body or not ("json" in content_type or content_type.startswith("text/")):
        return None
    text = body[:BODY_PREVIEW_BYTES].decode("utf-8", errors="replace")
    return text + ("..." if len(body) > BODY_PREVIEW_BYTES else "")
