"""The viser view: the needle as a tube, its tip trail, drive and tendon state, and a uPlot of
reference, measured and (on a simulated bench) true bend over the last 20 s; with MR tracking,
the tip the coils give (seed 003, Fig. 11) as a marker and its direction as a short line.

Runs in the web process on its own thread at 30 Hz (paced on monotonic deadlines), reading the
telemetry mirror. Bench frame to view: the needle's shaft (+z) runs along the view's +x and a
positive bend lifts the tip (+x of the bench is the view's +z, "up").
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import viser
import viser.transforms as vtf
from viser import uplot

from backend.core.link import TelemetryMirror
from backend.viz.tube import tube_faces, tube_vertices

log = logging.getLogger(__name__)

MM = 1e-3  # the scene is in metres
FBG_NEEDLE_RADIUS_MM = 0.635  # 18G
TUBE_SIDES = 12
PLOT_WINDOW_S = 20.0
PLOT_POINTS = 400  # 20 Hz over the window: enough for the eye, a sixth of the telemetry rate
MRI_TIP_RADIUS_MM = 0.8
MRI_DIRECTION_MM = 10.0  # the direction line's length ahead of the tip
MRI_TIP_COLOR = (220, 40, 200)
# columns: images of bench x, y, z in the view
BENCH_TO_VIEW = vtf.SO3.from_matrix(np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]))


class VizServer:
    def __init__(
        self,
        host: str,
        port: int,
        mirror: TelemetryMirror,
        needle_radius_mm: float,
        rate_hz: float = 30.0,
    ) -> None:
        self.host = host
        self.port = port
        self.mirror = mirror
        self.rate_hz = rate_hz
        self._radius = needle_radius_mm * MM
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.server: viser.ViserServer | None = None
        self.updates = 0
        self.update_hz = 0.0
        self._n_points = 0

    def start(self) -> None:
        server = viser.ViserServer(
            host=self.host, port=self.port, label="needlebench", verbose=False
        )
        self.server = server
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.06, -0.22, 0.07)
        server.initial_camera.look_at = (0.07, 0.0, 0.0)
        server.scene.add_grid(
            "/grid",
            width=0.3,
            height=0.3,
            cell_size=0.01,
            section_size=0.05,
            position=(0.1, 0.0, -0.03),
        )
        root = server.scene.add_frame("/bench", wxyz=BENCH_TO_VIEW.wxyz, show_axes=False)
        self._root = root
        self._mesh = server.scene.add_mesh_simple(
            "/bench/needle",
            np.zeros((3, 3), np.float32),
            np.array([[0, 1, 2]], np.uint32),
            color=(190, 190, 200),
        )
        self._trail = server.scene.add_point_cloud(
            "/bench/tip_trail",
            np.zeros((1, 3), np.float32),
            (255, 140, 0),
            point_size=0.0008,
            point_shape="circle",
        )
        # the FBG needle beside the tendon needle, turned so its bending plane is vertical too
        fbg_frame = server.scene.add_frame(
            "/bench/fbg",
            position=(0.0, 0.04, 0.0),
            wxyz=vtf.SO3.from_z_radians(np.pi / 2).wxyz,
            show_axes=False,
        )
        self._fbg_frame = fbg_frame
        self._fbg_mesh = server.scene.add_mesh_simple(
            "/bench/fbg/shape",
            np.zeros((3, 3), np.float32),
            np.array([[0, 1, 2]], np.uint32),
            color=(90, 170, 255),
            visible=False,
        )
        self._fbg_markers = server.scene.add_point_cloud(
            "/bench/fbg/active_areas",
            np.zeros((1, 3), np.float32),
            (255, 200, 0),
            point_size=0.003,
            point_shape="circle",
            visible=False,
        )
        self._fbg_truth = server.scene.add_point_cloud(
            "/bench/fbg/truth",
            np.zeros((1, 3), np.float32),
            (40, 200, 80),
            point_size=0.0007,
            point_shape="circle",
            visible=False,
        )
        self._fbg_points = 0
        # drawn where the scanner frame puts it: on the simulated bench the emulated scanner's
        # frame is the needle's; a real scanner's needs a registration the bench does not have
        self._mri_tip = server.scene.add_icosphere(
            "/bench/mri_tip",
            radius=MRI_TIP_RADIUS_MM * MM,
            color=MRI_TIP_COLOR,
            subdivisions=2,
            visible=False,
        )
        self._mri_direction = server.scene.add_line_segments(
            "/bench/mri_tip_direction",
            np.zeros((1, 2, 3), np.float32),
            MRI_TIP_COLOR,
            thickness=2.0,
            thickness_units="screen",
            visible=False,
        )
        self._mri_seen: tuple[Any, ...] | None = None
        with server.gui.add_folder("Bend angle"):
            self._plot = server.gui.add_uplot(
                data=(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1)),
                series=(
                    uplot.Series(label="t (s)"),
                    uplot.Series(label="reference", stroke="#d62728", width=2),
                    uplot.Series(label="measured", stroke="#1f77b4", width=1),
                    uplot.Series(label="true", stroke="#2ca02c", width=1),
                ),
                scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
                aspect=1.6,
            )
        with server.gui.add_folder("Drives and tendons"):
            self._state_md = server.gui.add_markdown("waiting for the bench core ...")
        self._us_image: Any = None  # the ultrasound overlay, added when the first frame arrives
        self._us_jpeg: bytes | None = None
        self._thread = threading.Thread(target=self._run, name="viz", daemon=True)
        self._thread.start()

    def status(self) -> dict[str, Any]:
        clients = 0 if self.server is None else len(self.server.get_clients())
        return {"update_hz": round(self.update_hz, 1), "clients": clients, "updates": self.updates}

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        k = 0
        window_start, window_updates = next_t, 0
        while not self._stop.is_set():
            next_t += period
            now = time.monotonic()
            if now - window_start >= 1.0:
                self.update_hz = (self.updates - window_updates) / (now - window_start)
                window_start, window_updates = now, self.updates
            try:
                self.update(full=k % 6 == 0)
            except Exception:  # the view must not die of one bad snapshot
                log.exception("viz update failed")
            k += 1
            delay = next_t - time.monotonic()
            if delay < -period:
                next_t = time.monotonic()  # a whole period behind: skip rather than burst
            elif delay > 0 and self._stop.wait(delay):
                break
            # late by less than a period: the next update goes at once, so that a busy web
            # process costs the view its phase, not its rate

    def _update_fbg(self, snap: dict[str, Any]) -> None:
        shapes = [s for s in snap.get("shapes") or [] if s.get("points_mm")]
        if not shapes:
            return
        sh = shapes[0]
        pts = np.asarray(sh["points_mm"], dtype=float) * MM
        if len(pts) != self._fbg_points:
            self._fbg_mesh.faces = tube_faces(len(pts), TUBE_SIDES)
            self._fbg_points = len(pts)
        self._fbg_mesh.vertices = tube_vertices(pts, FBG_NEEDLE_RADIUS_MM * MM, TUBE_SIDES)
        self._fbg_mesh.visible = True
        if sh.get("markers_mm"):
            self._fbg_markers.points = (np.asarray(sh["markers_mm"]) * MM).astype(np.float32)
            self._fbg_markers.visible = True
        truth = (snap.get("truth") or {}).get("fbg_points_mm")
        if truth:
            self._fbg_truth.points = (np.asarray(truth) * MM).astype(np.float32)
            self._fbg_truth.visible = True

    def _update_mri_tip(self, snap: dict[str, Any]) -> None:
        """The first MR-tracked estimator's tip and direction, hidden until there is one."""
        got = mri_tip_marker(snap)
        if got is None:
            self._mri_tip.visible = self._mri_direction.visible = False
            self._mri_seen = None
            return
        tip, segment = got
        key = tuple(segment.ravel().tolist())
        if key == self._mri_seen:
            return
        self._mri_seen = key
        self._mri_tip.position = tip
        self._mri_direction.points = segment
        self._mri_tip.visible = self._mri_direction.visible = True

    def _update_ultrasound(self) -> None:
        """The first ultrasound estimator's newest annotated frame, in its own GUI folder."""
        names = self.mirror.overlay_names()
        got = self.mirror.overlay(names[0]) if names else None
        if got is None or got[1] is self._us_jpeg or self.server is None:
            return
        self._us_jpeg = got[1]
        frame = cv2.imdecode(np.frombuffer(got[1], np.uint8), cv2.IMREAD_COLOR)
        if frame is None:
            log.warning("an unreadable ultrasound overlay frame from %s", names[0])
            return
        rgb = np.ascontiguousarray(frame[:, :, ::-1])
        if self._us_image is None:
            with self.server.gui.add_folder(f"Ultrasound ({names[0]})"):
                self._us_image = self.server.gui.add_image(rgb, format="jpeg", jpeg_quality=80)
        else:
            self._us_image.image = rgb

    def update(self, full: bool = True) -> None:
        snap = self.mirror.latest
        if snap is None or self.server is None:
            return
        needle = snap.get("needle")
        if needle and needle.get("points_mm"):
            pts = np.asarray(needle["points_mm"], dtype=float) * MM
            if len(pts) != self._n_points:
                self._mesh.faces = tube_faces(len(pts), TUBE_SIDES)
                self._n_points = len(pts)
            self._mesh.vertices = tube_vertices(pts, self._radius, TUBE_SIDES)
            trail = self.mirror.tip_trail()
            if trail:
                self._trail.points = (np.asarray(trail, dtype=np.float32) * MM).astype(np.float32)
        self._update_fbg(snap)
        self._update_mri_tip(snap)
        rows = self.mirror.history(PLOT_WINDOW_S)
        if rows:
            step = max(1, len(rows) // PLOT_POINTS)
            rows = rows[::-1][::step][::-1]  # decimate, keeping the newest sample
            arr = np.array([[np.nan if v is None else v for v in r] for r in rows], dtype=float)
            arr[:, 0] -= arr[-1, 0]  # seconds before now
            arr = arr.astype(np.float32)
            self._plot.data = (arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3])
        if full:
            self._state_md.content = _state_markdown(snap)
            self._update_ultrasound()
        self.updates += 1


def mri_tip_marker(
    snap: dict[str, Any],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float32]] | None:
    """Where to draw the MR-tracked tip: its position (bench frame, m) and a (1, 2, 3) segment
    from it ``MRI_DIRECTION_MM`` along its direction; None when no MR estimator has a tip (the
    snapshot's estimator rows carry ``tip_mm`` and ``direction``, scanner frame, mm)."""
    for row in snap.get("angles") or []:
        if row.get("kind") != "mri_bend_angle":
            continue
        tip_mm, direction = row.get("tip_mm"), row.get("direction")
        if not tip_mm or not direction or None in (*tip_mm, *direction):
            continue
        tip = np.asarray(tip_mm, dtype=np.float64) * MM
        u = np.asarray(direction, dtype=np.float64)
        norm = float(np.linalg.norm(u))
        if tip.shape != (3,) or u.shape != (3,) or not np.isfinite(norm) or norm == 0.0:
            continue
        ahead = tip + (MRI_DIRECTION_MM * MM / norm) * u
        return tip, np.stack([tip, ahead])[None].astype(np.float32)
    return None


def _fbg_lines(snap: dict[str, Any]) -> list[str]:
    lines = []
    for sh in snap.get("shapes") or []:
        kc = sh.get("kappa_c_per_mm")
        lines.append(
            f"FBG shape {sh['name']}: solved {sh['solved']}, skipped {sh['skipped']}"
            + (f", {sh['solve_ms_p50']:.2f} ms" if sh.get("solve_ms_p50") else "")
            + (f", kappa_c {kc[0] * 1e3:.3f} 1/m" if kc else "")
        )
    return lines


def _state_markdown(snap: dict[str, Any]) -> str:
    ctl = snap.get("controller") or {}
    lines = [
        f"**{ctl.get('state', '?')}**",
        "",
        "| axis | state | position | current |",
        "|---|---|---|---|",
    ]
    for ax in snap.get("axes") or []:
        pos = ax.get("position")
        cur = ax.get("current_a")
        lines.append(
            f"| {ax['name']} | {ax['state']} | {'' if pos is None else f'{pos:.3f}'} {ax.get('unit', '')} "
            f"| {'' if cur is None else f'{cur * 1e3:.0f} mA'} |"
        )
    truth = snap.get("truth")
    if truth:
        f = truth.get("tendon_force_n") or []
        lines += [
            "",
            "tendon tension (twin): " + ", ".join(f"{v:.2f} N" for v in f if v is not None),
        ]
        steer = truth.get("steering")
        if steer:
            lines.append(
                f"insertion {steer['insertion_mm']:.1f} mm (tip {steer['depth_mm']:.1f} mm deep), "
                f"spin {steer['spin_deg']:.0f} deg"
            )
    return "\n".join(lines)
