"""``needlebench ultrasound detect`` on stills and a video of rendered scanner screens."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from backend.cli import build
from tests.unit.test_us_tip import frame_at, noise_image, scanner, wire_phantom


def run(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(build(), list(args))
    return result.exit_code, result.stdout, result.stderr


def test_stills_give_the_tip_in_px_and_mm_or_found_false(tmp_path: Path) -> None:
    world, us = scanner("water", 2)
    needle = tmp_path / "needle.png"
    cv2.imwrite(str(needle), frame_at(world, us, 18.0, 1))
    truth = us.tip_pixel(0.0)
    assert truth is not None
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), us.renderer.render_section(None, 2))
    code, out, err = run("ultrasound", "detect", str(needle), str(empty), "--json")
    assert code == 0, err
    data = json.loads(out)
    first, second = data["frames"]
    assert first["file"] == str(needle)
    assert first["found"] is True
    assert first["x_px"] == pytest.approx(truth[0], abs=0.2)
    assert first["y_px"] == pytest.approx(truth[1], abs=0.2)
    assert first["x_mm"] == pytest.approx(first["x_px"] * 0.1, abs=1e-3)
    assert first["y_mm"] == pytest.approx(first["y_px"] * 0.1, abs=1e-3)
    assert first["depth_mm"] == pytest.approx(us.params.needle_depth_mm, abs=0.05)
    assert 0.5 <= first["confidence"] <= 1.0
    assert "frame" not in first
    assert second["found"] is False
    assert second["x_px"] is None
    assert second["x_mm"] is None
    assert second["y_mm"] is None
    assert data["calibration"][0]["mm_per_px"] == pytest.approx(0.1, rel=1e-3)
    assert data["calibration"][0]["from"] == "depth scale"


def test_a_video_gives_one_entry_per_frame(tmp_path: Path) -> None:
    world, us = scanner("air", 3)
    path = tmp_path / "sweep.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (640, 480), False)
    truths = []
    for k, bend in enumerate(np.linspace(-20.0, 20.0, 12)):
        writer.write(frame_at(world, us, float(bend), k))
        truths.append(us.tip_pixel(0.0))
    writer.release()
    code, out, err = run("ultrasound", "detect", str(path), "--json")
    assert code == 0, err
    frames = json.loads(out)["frames"]
    assert [f["frame"] for f in frames] == list(range(12))
    assert all(f["found"] for f in frames)
    for f, truth in zip(frames, truths, strict=True):
        assert truth is not None
        # MJPEG is lossy; the position survives it to a few hundredths of a millimetre
        assert math.hypot(f["x_px"] - truth[0], f["y_px"] - truth[1]) < 0.5
    code, out, _ = run("ultrasound", "detect", str(path))
    assert code == 0
    assert "found" in out
    assert "12 of 12" in out


def test_without_a_depth_scale_the_scale_must_be_given(tmp_path: Path) -> None:
    world, us = scanner("water", 4, overlay=False)
    still = tmp_path / "bare.png"
    cv2.imwrite(str(still), frame_at(world, us, -9.0))
    code, _, err = run("ultrasound", "detect", str(still), "--json")
    assert code == 2
    assert "--mm-per-px" in err
    assert "Traceback" not in err
    code, out, err = run("ultrasound", "detect", str(still), "--mm-per-px", "0.1", "--json")
    assert code == 0, err
    row = json.loads(out)["frames"][0]
    assert row["found"] is True
    assert "depth_mm" not in row
    truth = us.tip_pixel(0.0)
    assert truth is not None
    assert row["x_px"] == pytest.approx(truth[0], abs=0.2)


@pytest.mark.parametrize(
    ("name", "content", "what"),
    [
        ("broken.png", b"not a png at all", "not an image"),
        ("notes.txt", b"hello", "not an image or a video"),
        ("absent.avi", None, "no such file"),
    ],
)
def test_unreadable_files_fail_clearly(
    tmp_path: Path, name: str, content: bytes | None, what: str
) -> None:
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    code, out, err = run("ultrasound", "detect", str(path), "--json")
    assert code == 2
    assert what in err
    assert str(path) in err
    assert "Traceback" not in err + out


def test_the_scale_from_a_calibration_image_for_every_file(tmp_path: Path) -> None:
    """A screen without a depth scale, calibrated on a wire phantom imaged at the same depth
    setting (0.1 mm per px, wires 5 mm apart)."""
    world, us = scanner("water", 4, overlay=False)
    still = tmp_path / "bare.png"
    cv2.imwrite(str(still), frame_at(world, us, 11.0))
    truth = us.tip_pixel(0.0)
    assert truth is not None
    phantom = tmp_path / "wires.png"
    cv2.imwrite(str(phantom), wire_phantom(us.params.mm_per_px, spacing_mm=5.0))
    code, out, err = run(
        "ultrasound", "detect", str(still), str(still), "--json",
        "--calibration-image", str(phantom), "--target-spacing-mm", "5",
    )  # fmt: skip
    assert code == 0, err
    data = json.loads(out)
    assert len(data["frames"]) == 2
    row = data["frames"][0]
    assert row["found"] is True
    assert row["x_px"] == pytest.approx(truth[0], abs=0.2)
    for calib in data["calibration"]:
        assert calib["from"] == "calibration image"
        assert calib["calibration_image"] == str(phantom)
        assert calib["mm_per_px"] == pytest.approx(us.params.mm_per_px, rel=0.01)
        assert row["x_mm"] == pytest.approx(row["x_px"] * calib["mm_per_px"], abs=1e-3)
    # the spacing sets the scale: the same image read as wires 10 mm apart is twice as coarse
    code, out, err = run(
        "ultrasound", "detect", str(still), "--json",
        "--calibration-image", str(phantom), "--target-spacing-mm", "10",
    )  # fmt: skip
    assert code == 0, err
    assert json.loads(out)["calibration"][0]["mm_per_px"] == pytest.approx(0.2, rel=0.01)


@pytest.mark.parametrize(
    ("image", "options", "what"),
    [
        ("garbage", ["--target-spacing-mm", "5"], "not an image"),
        ("absent", ["--target-spacing-mm", "5"], "no such file"),
        ("noise", ["--target-spacing-mm", "5"], "targets"),
        ("wires", [], "needs --target-spacing-mm"),
        ("wires", ["--target-spacing-mm", "5", "--mm-per-px", "0.1"], "not both"),
        (None, ["--target-spacing-mm", "5"], "needs --calibration-image"),
    ],
)
def test_a_bad_calibration_image_or_options_fail_clearly(
    tmp_path: Path, image: str | None, options: list[str], what: str
) -> None:
    world, us = scanner("water", 4, overlay=False)
    still = tmp_path / "bare.png"
    cv2.imwrite(str(still), frame_at(world, us, 0.0))
    files = {
        "garbage": b"\x89PNG\r\n\x1a\n truncated",
        "noise": cv2.imencode(".png", noise_image())[1].tobytes(),
        "wires": cv2.imencode(".png", wire_phantom(0.1))[1].tobytes(),
    }
    args = ["ultrasound", "detect", str(still), "--json", *options]
    if image is not None:
        path = tmp_path / f"{image}.png"
        if image in files:
            path.write_bytes(files[image])
        args += ["--calibration-image", str(path)]
    code, out, err = run(*args)
    assert code == 2
    assert what in err
    if image in ("garbage", "absent", "noise"):
        assert f"calibration image {tmp_path / f'{image}.png'}" in err
    assert "Traceback" not in err + out
    assert out == ""
