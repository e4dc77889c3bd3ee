"""Live needle shape from the FBG interrogator (seed 001), solved in a worker process.

Each peak set becomes curvatures on the bench's thread (eq. 3 with temperature compensation, a
few microseconds); the solve itself runs in ``shape_worker``. Samples wait in a bounded queue
while the worker is busy; when it overflows, the oldest are skipped and counted, so the count of
skipped samples says how far the solver is from the interrogator's rate.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing as mp
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from backend.config import FbgNeedleConfig, FbgShapeEstimatorConfig
from backend.estimation.shape_worker import worker_main
from backend.records import AngleEstimate, ShapeEstimate
from hardware.samples import FbgSample, Quality

log = logging.getLogger(__name__)

MAX_BATCH = 20  # samples per hand-over: bounds the worker's latency and the message size
RECORDS_PER_POLL = 3  # 1500 results/s at 500 Hz, more than the interrogator gives
MESSAGES_PER_POLL = 2
# The summary goes into every telemetry snapshot (60 Hz, on the loop thread): what does not change
# with each estimate is recomputed at most this often
SUMMARY_STATS_S = 0.5


@dataclass
class ShapeStats:
    received: int = 0
    solved: int = 0
    skipped: int = 0
    failed: int = 0
    last_error: str | None = None
    solve_ms: deque[float] = field(default_factory=lambda: deque(maxlen=1000))


class FbgShapeEstimator:
    def __init__(self, cfg: FbgShapeEstimatorConfig, needle: FbgNeedleConfig) -> None:
        self._out_seq = 0
        if needle.reference is None:
            raise ValueError(
                f"needle {needle.name!r} has no reference wavelengths: calibrate it first"
            )
        self.cfg = cfg
        self.name = cfg.name
        self.needle = needle
        self._reference = needle.reference
        self._calibration = needle.calibration
        self._pending: deque[tuple[int, float, float | None, tuple[np.ndarray, ...]]] = deque(
            maxlen=cfg.max_pending
        )
        self._results: deque[dict[str, Any]] = deque()
        self._next_solve_s = -math.inf
        self._busy = False
        self._conn: Connection | None = None
        self._proc: BaseProcess | None = None
        self.stats = ShapeStats()
        self.latest: ShapeEstimate | None = None
        self.latest_drawn: ShapeEstimate | None = None  # the newest one with points
        self._drawn_lists: tuple[ShapeEstimate | None, Any, Any] = (None, None, None)
        self._solve_pct: tuple[float, float | None, float | None] = (-math.inf, None, None)
        self.publish_angle = (
            False  # the bench turns it on when the controller closes the loop on it
        )

    @property
    def spec(self) -> dict[str, Any]:
        c = self.cfg
        return {
            "model": c.model,
            "insertion_depth_mm": c.insertion_depth_mm,
            "s_star_mm": c.s_star_mm,
            "distances_mm": list(self.needle.distances_from_tip_mm),
            "weights": list(self.needle.weights),
            "poisson_ratio": self.needle.poisson_ratio,
            "curvature_noise_per_m": c.curvature_noise_per_m,
            "reference_nm": self._reference,
            "calibration": self._calibration,
        }

    def start(self) -> None:
        ctx = mp.get_context("spawn")
        here, there = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(
            target=worker_main, args=(there, self.spec), name=f"shape-{self.name}", daemon=True
        )
        self._proc.start()
        there.close()
        self._conn = here

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(BrokenPipeError, OSError):
                self._conn.send(("stop",))
        if self._proc is not None:
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(2.0)
            self._proc = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def set_reference(self, reference_nm: list[list[float]]) -> None:
        """Measure the shifts from these unstrained peaks from now on (a baseline taken on the
        bench: one list per channel, one peak per active area, in nm)."""
        n_areas = len(self.needle.active_areas)
        if len(reference_nm) != self.needle.channels or any(
            len(ch) != n_areas or not all(math.isfinite(x) and x > 0 for x in ch)
            for ch in reference_nm
        ):
            raise ValueError(
                f"a reference for {self.name!r} is {self.needle.channels} channels x {n_areas} "
                "finite, positive wavelengths in nm"
            )
        self._reference = np.array(reference_nm, dtype=np.float64)
        if self._conn is not None:
            with contextlib.suppress(BrokenPipeError, OSError):
                self._conn.send(("reference", self._reference))

    def update(self, sample: FbgSample) -> list[Any]:
        """Queue one peak set; returns nothing (results come from ``poll``)."""
        self.stats.received += 1
        chans = sample.wavelengths_nm
        n_areas = len(self.needle.active_areas)
        if len(chans) < self.needle.channels or any(
            len(chans[c]) != n_areas for c in range(self.needle.channels)
        ):
            self.stats.failed += 1
            self.stats.last_error = (
                f"sample {sample.seq}: peak counts {sample.peak_counts} do not match "
                f"{self.needle.channels} channels x {n_areas} gratings"
            )
            return []
        rate = self.cfg.max_solve_rate_hz
        if rate is not None:
            if sample.host_time_s < self._next_solve_s:
                self.stats.skipped += 1
                return []
            self._next_solve_s = max(self._next_solve_s + 1.0 / rate, sample.host_time_s)
        if len(self._pending) == self._pending.maxlen:
            self.stats.skipped += 1
        # the worker turns peaks into curvatures (eq. 3): the bench thread only queues them
        self._pending.append(
            (sample.seq, sample.host_time_s, sample.device_time_s, chans[: self.needle.channels])
        )
        return []

    def poll(self) -> list[Any]:
        """Collect finished solves and hand the worker the next batch. Results become bus records
        a few per call, so a large batch never lands on one control period."""
        conn = self._conn
        if conn is not None:
            try:
                for _ in range(MESSAGES_PER_POLL):
                    if not (self._busy and conn.poll()):
                        break
                    msg = conn.recv()
                    if msg == "done":
                        self._busy = False
                    else:
                        self._results.extend(msg)
                if not self._busy and self._pending:
                    batch = list(self._pending)[-MAX_BATCH:]
                    self.stats.skipped += len(self._pending) - len(batch)
                    self._pending.clear()
                    conn.send(
                        (
                            "solve",
                            {
                                "seq": [b[0] for b in batch],
                                "host_time_s": [b[1] for b in batch],
                                "device_time_s": [b[2] for b in batch],
                                "wavelengths_nm": np.stack([np.stack(b[3]) for b in batch]),
                            },
                        )
                    )
                    self._busy = True
            except (EOFError, BrokenPipeError, OSError) as exc:
                self.stats.last_error = f"shape worker is gone: {exc!r}"
                self._conn = None
        out: list[Any] = []
        for _ in range(min(len(self._results), RECORDS_PER_POLL)):
            out.extend(self._records(self._results.popleft()))
        return out

    def _records(self, res: dict[str, Any]) -> list[Any]:
        if "error" in res:
            self.stats.failed += 1
            self.stats.last_error = f"sample {res['seq']}: {res['error']}"
            return []
        self.stats.solved += 1
        self.stats.solve_ms.append(res["solve_ms"])
        # the solver takes the latest peak set and skips the rest (counted in ``skipped``): its
        # outputs are numbered on their own, so a skipped scan is not a lost shape
        self._out_seq += 1
        est = ShapeEstimate(
            seq=self._out_seq,
            source_seq=res["seq"],
            host_time_s=res["host_time_s"],
            device_time_s=res["device_time_s"],
            quality=Quality.OK,
            source=self.name,
            model=self.cfg.model,
            insertion_depth_mm=self.cfg.insertion_depth_mm,
            omega_init_per_mm=tuple(res["omega_init_per_mm"]),
            kappa_c_per_mm=tuple(res["kappa_c_per_mm"]),
            tip_mm=tuple(res["tip_mm"]),
            tip_bend_deg=res["tip_bend_deg"],
            points_mm=None if res["points_mm"] is None else tuple(map(tuple, res["points_mm"])),
            markers_mm=None if res["markers_mm"] is None else tuple(map(tuple, res["markers_mm"])),
            residual_per_m=tuple(tuple(r) for r in res["residual_per_m"]),
            solve_ms=res["solve_ms"],
        )
        self.latest = est
        if est.points_mm is not None:
            self.latest_drawn = est
        if not self.publish_angle:
            return [est]
        angle = AngleEstimate(
            seq=self._out_seq,
            host_time_s=res["host_time_s"],
            device_time_s=res["device_time_s"],
            quality=Quality.OK,
            source=self.name,
            angle_deg=res["tip_bend_deg"],
        )
        return [est, angle]

    def summary(self, now: float) -> dict[str, Any]:
        s = self.stats
        at, p50, p90 = self._solve_pct
        if now - at >= SUMMARY_STATS_S or now < at:
            ms = sorted(s.solve_ms)
            p50 = ms[len(ms) // 2] if ms else None
            p90 = ms[int(0.9 * (len(ms) - 1))] if ms else None
            self._solve_pct = (now, p50, p90)
        est = self.latest
        points, markers = self._drawn_as_lists()
        return {
            "name": self.name,
            "model": self.cfg.model,
            "insertion_depth_mm": self.cfg.insertion_depth_mm,
            "received": s.received,
            "solved": s.solved,
            "skipped": s.skipped,
            "failed": s.failed,
            "last_error": s.last_error,
            "solve_ms_p50": p50,
            "solve_ms_p90": p90,
            "age_s": None if est is None else now - est.host_time_s,
            "seq": None if est is None else est.source_seq,
            "points_mm": points,
            "markers_mm": markers,
            "tip_mm": None if est is None else list(est.tip_mm),
            "tip_bend_deg": None
            if est is None or not math.isfinite(est.tip_bend_deg)
            else est.tip_bend_deg,
            "kappa_c_per_mm": None if est is None else list(est.kappa_c_per_mm),
            "omega_init_per_mm": None if est is None else list(est.omega_init_per_mm),
        }

    def _drawn_as_lists(self) -> tuple[list[list[float]] | None, list[list[float]] | None]:
        """The drawn shape's points and markers as JSON-ready lists, converted once per shape
        rather than once per snapshot."""
        drawn, points, markers = self._drawn_lists
        if drawn is not self.latest_drawn:
            drawn = self.latest_drawn
            points = (
                None
                if drawn is None or drawn.points_mm is None
                else [list(p) for p in drawn.points_mm]
            )
            markers = (
                None
                if drawn is None or drawn.markers_mm is None
                else [list(p) for p in drawn.markers_mm]
            )
            self._drawn_lists = (drawn, points, markers)
        return points, markers
