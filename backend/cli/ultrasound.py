"""``needlebench ultrasound detect``: the needle-tip detector on a lab's own recordings.

Each FILE is a still image (PNG, JPEG, TIFF, ...) or a video OpenCV can read. Stills are each
detected on their own; a video's frames are tracked in order, gated by the previous tip, as the
bench does live. Pixels become millimetres through ``--mm-per-px``, or through a wire phantom's
image (``--calibration-image`` with ``--target-spacing-mm``: a line of point targets that far
apart, measured once for all files), or else through the scanner's depth scale found on the
screen (per file). Coordinates: x to the right, y down, the
centre of the needle's cross-section; (0, 0) is the centre of the top-left pixel, and ``x_mm``,
``y_mm`` are the same coordinates scaled (``depth_mm`` adds the depth below the probe face when
the depth scale shows where that is).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import numpy.typing as npt
import typer

from backend.cli.common import emit, fail
from backend.config import UltrasoundDetectorConfig
from backend.estimation.us_tip import (
    DepthScale,
    FrameError,
    TipDetection,
    TipDetector,
    as_grey,
    depth_scale,
    scale_from_calibration_image,
)

app = typer.Typer(no_args_is_help=True, help="Ultrasound tip tracking (seed 000, section 2.2).")

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}


def _frames(path: Path) -> Iterator[tuple[int | None, npt.NDArray[np.uint8]]]:
    """(frame index or None for a still, grey frame) of one file; ``ValueError`` when the file
    is neither an image nor a video OpenCV can read."""
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    if path.suffix.lower() in IMAGE_SUFFIXES:
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"{path}: not an image OpenCV can decode")
        yield None, np.asarray(img, np.uint8)
        return
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise ValueError(f"{path}: not an image or a video OpenCV can open")
        k = 0
        while True:
            ok, frame = cap.read()
            if not ok or frame is None:
                break
            yield k, as_grey(np.asarray(frame, np.uint8))
            k += 1
        if k == 0:
            raise ValueError(f"{path}: a video without a frame OpenCV can decode")
    finally:
        cap.release()


def _row(
    path: Path, index: int | None, det: TipDetection, mm_per_px: float, scale: DepthScale | None
) -> dict[str, Any]:
    row: dict[str, Any] = {"file": str(path)}
    if index is not None:
        row["frame"] = index
    found = det.found and det.x_px is not None and det.y_px is not None
    x = det.x_px if found else None
    y = det.y_px if found else None
    row.update(
        found=found,
        x_px=None if x is None else round(x, 3),
        y_px=None if y is None else round(y, 3),
        x_mm=None if x is None else round(x * mm_per_px, 4),
        y_mm=None if y is None else round(y * mm_per_px, 4),
        confidence=round(det.confidence, 3),
        outcome=det.outcome.value,
    )
    if scale is not None:
        row["depth_mm"] = None if y is None else round((y - scale.zero_row_px) * mm_per_px, 4)
    if not found:
        row["reason"] = det.reason
    return row


def _detect_file(
    path: Path, mm_per_px: float | None, cfg: UltrasoundDetectorConfig, scale_from: str
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    detector: TipDetector | None = None
    scale: DepthScale | None = None
    scale_mm = mm_per_px
    for index, grey in _frames(path):
        if detector is None or index is None:
            if scale_mm is None:
                scale = depth_scale(grey)
                if scale is None:
                    raise ValueError(
                        f"{path}: no depth scale found on the screen to calibrate from; "
                        "give --mm-per-px or --calibration-image"
                    )
                scale_mm = scale.mm_per_px
            elif scale is None:
                scale = depth_scale(grey)  # only for depth_mm; the given scale rules
            try:
                detector = TipDetector(cfg, scale_mm)
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from None
        assert scale_mm is not None
        try:
            det = detector.detect(grey)
        except FrameError as exc:
            where = "" if index is None else f" frame {index}"
            raise ValueError(f"{path}{where}: {exc}") from None
        rows.append(_row(path, index, det, scale_mm, scale))
    if scale_mm is None:  # pragma: no cover - _frames yields a frame or raises
        raise ValueError(f"{path}: no frames")
    calib = {
        "file": str(path),
        "mm_per_px": round(scale_mm, 6),
        "from": scale_from if mm_per_px is not None else "depth scale",
        "frames": len(rows),
    }
    return rows, calib


@app.command("detect")
def detect(
    files: Annotated[list[Path], typer.Argument(help="still images or videos")],
    mm_per_px: Annotated[
        float | None,
        typer.Option("--mm-per-px", min=1e-6, help="image scale; default: the depth scale"),
    ] = None,
    roi: Annotated[
        tuple[int, int, int, int] | None,
        typer.Option("--roi", help="x y width height searched; default: the B-mode image"),
    ] = None,
    calibration_image: Annotated[
        Path | None,
        typer.Option(
            "--calibration-image",
            help="image scale from a wire phantom's image: a line of point targets",
        ),
    ] = None,
    target_spacing_mm: Annotated[
        float | None,
        typer.Option(
            "--target-spacing-mm", min=1e-6, help="spacing of the calibration image's targets"
        ),
    ] = None,
    needle_radius_mm: Annotated[
        float, typer.Option("--needle-radius-mm", min=0.05, help="outer radius of the needle")
    ] = 1.0,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Find the needle's cross-section in each frame: pixel and mm position and confidence,
    or found: false where there is no needle (never a guess)."""
    cfg = UltrasoundDetectorConfig(roi_px=roi, needle_radius_mm=needle_radius_mm)
    scale_mm, scale_from = _given_scale(mm_per_px, calibration_image, target_spacing_mm)
    frames: list[dict[str, Any]] = []
    calibration: list[dict[str, Any]] = []
    for path in files:
        try:
            rows, calib = _detect_file(path, scale_mm, cfg, scale_from)
        except ValueError as exc:
            raise fail(str(exc)) from None
        if calibration_image is not None:
            calib["calibration_image"] = str(calibration_image)
        frames.extend(rows)
        calibration.append(calib)
    result: dict[str, Any] = {"frames": frames, "calibration": calibration}
    if as_json:
        emit(result, True)
        return
    found = sum(1 for f in frames if f["found"])
    emit(
        {"frames": [_short(f) for f in frames], "found": f"{found} of {len(frames)}"},
        False,
    )


def _given_scale(
    mm_per_px: float | None, image: Path | None, spacing_mm: float | None
) -> tuple[float | None, str]:
    """The scale the options give, and where it came from; None: each file's depth scale.
    Exits with status 2 on options that do not go together or an image without a scale."""
    if image is None:
        if spacing_mm is not None:
            raise fail("--target-spacing-mm needs --calibration-image")
        return mm_per_px, "option"
    if mm_per_px is not None:
        raise fail("give --mm-per-px or --calibration-image, not both")
    if spacing_mm is None:
        raise fail(f"--calibration-image {image} needs --target-spacing-mm (the targets' spacing)")
    try:
        return scale_from_calibration_image(image, spacing_mm), "calibration image"
    except ValueError as exc:
        raise fail(str(exc)) from None


def _short(row: dict[str, Any]) -> dict[str, Any]:
    keep = ("file", "frame", "found", "x_px", "y_px", "x_mm", "y_mm", "confidence")
    return {k: row[k] for k in keep if k in row}
