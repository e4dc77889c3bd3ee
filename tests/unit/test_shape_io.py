"""Shape solve requests (API body / CLI input), FBG needle files and their JSON twin format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from backend.cli import build
from backend.config import FbgNeedleConfig, load_needle
from backend.estimation.shape_request import ShapeSolveRequest, solve
from backend.experiments.fbg_files import (
    from_nss_json,
    read_nss_json,
    to_nss_json,
    write_needle_yaml,
)
from backend.models.shape import CurvatureNoise, ShapeInputError, ShapeSolver, reference_shape
from tests.conftest import ROOT

NEEDLES = ROOT / "configs" / "needles"
FBG = load_needle(NEEDLES / "fbg-3ch-4aa.yaml")
assert isinstance(FBG, FbgNeedleConfig)


def curvature_request(model: str = "single", **kw: object) -> dict:  # type: ignore[type-arg]
    s_star = kw.get("layer_boundary_mm") or kw.get("turn_depth_mm")
    kc = (0.0025, 0.004) if model == "double" else (0.003,)
    _, om, _ = reference_shape(
        model,
        125.0,
        (0.002, 0.0004, 0.0),
        kc,
        s_star,  # type: ignore[arg-type]
        s_eval_mm=np.array([115.0, 95.0, 60.0, 25.0]),
    )
    areas = [
        {"distance_from_tip_mm": d, "curvature_per_m": [om[0, j] * 1e3, om[1, j] * 1e3]}
        for j, d in enumerate((10.0, 30.0, 65.0, 100.0))
    ]
    return {"insertion_depth_mm": 125.0, "model": model, "active_areas": areas, **kw}


def test_solve_from_curvatures() -> None:
    resp = solve(ShapeSolveRequest.model_validate(curvature_request()), NEEDLES)
    assert resp.parameters.kappa_c_per_mm[0] == pytest.approx(0.003, rel=1e-4)
    assert resp.points_mm[0] == (0.0, 0.0, 0.0)
    assert resp.tip_mm[2] == pytest.approx(125.0, abs=0.5)
    assert len(resp.residuals) == 4
    assert all(r.inserted for r in resp.residuals)
    assert resp.arclength_mm[-1] == pytest.approx(125.0)


def test_solve_from_raw_wavelengths_with_the_needle() -> None:
    """Wavelengths of the emulated needle at a known shape go through calibration to the shape."""
    from hardware.sim.fbg_physics import FbgArrayPhysics

    phys = FbgArrayPhysics.nominal(
        (10.0, 30.0, 65.0, 100.0), angle_offsets_deg=SIM_OFFSETS, gains=SIM_GAINS
    )
    _, om, _ = reference_shape(
        "single",
        125.0,
        (0.002, 0.0004, 0.0),
        (0.003,),
        s_eval_mm=np.array([115.0, 95.0, 60.0, 25.0]),
    )
    lam = phys.wavelengths_nm(om[:2].T[None].copy(), np.array([23.5]))[0]
    req = ShapeSolveRequest(
        insertion_depth_mm=125.0, needle="fbg-3ch-4aa", wavelengths_nm=lam.tolist()
    )
    resp = solve(req, NEEDLES)
    assert resp.parameters.kappa_c_per_mm[0] == pytest.approx(0.003, rel=0.01)


# the emulated needle's as-built fibres (configs/sim.yaml), which the shipped calibration absorbs
SIM_OFFSETS = [2.0, -1.5, 3.0, -2.5, -1.0, 2.5, -3.0, 1.5, 1.5, -2.0, 0.5, 2.0]
SIM_GAINS = [1.02, 0.98, 1.01, 0.97, 0.99, 1.03, 0.98, 1.02, 1.01, 0.99, 1.02, 0.98]


def test_a_declared_curvature_noise_weighs_the_areas_by_inverse_variance() -> None:
    """With unequal reliability weights and noisy curvatures, a request that declares its noise
    is solved by the inverse-variance fit (the same as the solver given that noise), which
    differs from the reliability-only fit; an impossible noise is refused."""
    body = curvature_request()
    rng = np.random.default_rng(11)
    for area, w in zip(body["active_areas"], (0.216, 0.683, 0.075, 0.025), strict=True):
        area["curvature_per_m"] = [
            k + 0.05 * rng.standard_normal() for k in area["curvature_per_m"]
        ]
        area["weight"] = w
    plain = solve(ShapeSolveRequest.model_validate(body), NEEDLES)
    noisy_req = ShapeSolveRequest.model_validate({**body, "curvature_noise_per_m": 0.05})
    declared = solve(noisy_req, NEEDLES)
    direct = solve(
        noisy_req,
        NEEDLES,
        ShapeSolver(noise=CurvatureNoise(measurement_std_per_mm=0.05e-3)),
    )
    assert declared.tip_mm == pytest.approx(direct.tip_mm, abs=1e-9)
    assert (
        abs(declared.tip_mm[0] - plain.tip_mm[0]) + abs(declared.tip_mm[1] - plain.tip_mm[1]) > 1e-4
    )
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ValidationError, match="curvature_noise_per_m"):
            ShapeSolveRequest.model_validate({**body, "curvature_noise_per_m": bad})


@pytest.mark.parametrize(
    ("body", "fragment"),
    [
        ({"insertion_depth_mm": 125.0}, "either active_areas"),
        ({"insertion_depth_mm": 125.0, "wavelengths_nm": [[1.0]]}, "need a needle"),
        ({**curvature_request(), "model": "double"}, "needs layer_boundary_mm"),
        (
            {**curvature_request(), "model": "s", "turn_depth_mm": 200.0},
            "inside the insertion depth",
        ),
        ({**curvature_request(), "needle": "../etc/passwd"}, "not a file name"),
        ({**curvature_request(), "insertion_depth_mm": -1}, "greater than 0"),
    ],
)
def test_invalid_requests(body: dict, fragment: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ValidationError, match=fragment.replace("(", r"\(")):
        ShapeSolveRequest.model_validate(body)


def test_unsolvable_requests_say_why() -> None:
    with pytest.raises(ShapeInputError, match="no needle file 'nope'"):
        solve(ShapeSolveRequest.model_validate({**curvature_request(), "needle": "nope"}), NEEDLES)
    with pytest.raises(ShapeInputError, match="is a notched needle"):
        solve(ShapeSolveRequest.model_validate({**curvature_request(), "needle": "fs1"}), NEEDLES)
    shallow = ShapeSolveRequest.model_validate({**curvature_request(), "insertion_depth_mm": 25.0})
    with pytest.raises(ShapeInputError, match="active area"):
        solve(shallow, NEEDLES)
    wrong = ShapeSolveRequest(
        insertion_depth_mm=125.0, needle="fbg-3ch-4aa", wavelengths_nm=[[1550.0] * 3] * 3
    )
    with pytest.raises(ShapeInputError, match="needs 3 x 4"):
        solve(wrong, NEEDLES)


def test_nss_json_round_trip(tmp_path: Path) -> None:
    data = to_nss_json(FBG)
    assert data["Sensor Locations"] == {"1": 190.0, "2": 170.0, "3": 135.0, "4": 100.0}
    assert set(data) >= {
        "Sensor Locations",
        "Calibration Matrices",
        "weights",
        "length",
        "diameter",
        "Emod",
        "pratio",
    }
    path = tmp_path / "needle.json"
    path.write_text(json.dumps(data))
    back = read_nss_json(path)
    assert back.distances_from_tip_mm == FBG.distances_from_tip_mm
    assert np.allclose(back.calibration, FBG.calibration)
    assert back.weights == pytest.approx(FBG.weights)
    assert back.reference_wavelengths_nm == FBG.reference_wavelengths_nm
    out = tmp_path / "needle.yaml"
    write_needle_yaml(out, back)
    assert load_needle(out) == back


def test_nss_json_errors_name_the_key() -> None:
    with pytest.raises(ValueError, match="not a needle-shape-sensing calibration file"):
        from_nss_json({"length": 200}, "x")
    data = to_nss_json(FBG)
    data["Calibration Matrices"].pop(next(iter(data["Calibration Matrices"])))
    with pytest.raises(ValueError, match=r"no calibration matrix for the sensor at 190\.0 mm"):
        from_nss_json(data, "x")


def test_shape_solve_cli(tmp_path: Path) -> None:
    req = tmp_path / "req.json"
    req.write_text(json.dumps(curvature_request()))
    result = CliRunner().invoke(
        build(), ["shape", "solve", "--input", str(req), "--repeat", "20", "--json"]
    )
    assert result.exit_code == 0, result.stdout
    data = json.loads(result.stdout)
    assert data["timing_ms"]["n"] == 20
    assert data["timing_ms"]["median"] > 0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"insertion_depth_mm": 125.0}))
    result = CliRunner().invoke(build(), ["shape", "solve", "--input", str(bad)])
    assert result.exit_code == 2
    assert "either active_areas" in result.stderr


# -- the fbg CLI: calibrate, import-json, export-json ----------------------------------------------
def _sim_physics():  # type: ignore[no-untyped-def]
    from hardware.sim.fbg_physics import FbgArrayPhysics

    return FbgArrayPhysics.nominal(
        FBG.distances_from_tip_mm, angle_offsets_deg=SIM_OFFSETS, gains=SIM_GAINS
    )


def _jig_csv(tmp_path: Path, seed: int = 5) -> Path:
    """The paper's jig curvatures (13, the curved ones in 4 orientations) on the emulated needle,
    two insertions each rather than the paper's five (the weight fit's time grows with them), as
    the CSV a lab records."""
    from backend.experiments.fbg_jig import simulate_jig, write_jig_csv

    path = tmp_path / "jig.csv"
    session = simulate_jig(_sim_physics(), np.random.default_rng(seed), repetitions=2)
    write_jig_csv(path, session)
    return path


def _needle_copy(tmp_path: Path) -> Path:
    path = tmp_path / "needle.yaml"
    path.write_text((NEEDLES / "fbg-3ch-4aa.yaml").read_text())
    return path


def test_fbg_calibrate_cli_fits_validates_and_writes(tmp_path: Path) -> None:
    jig, needle = _jig_csv(tmp_path), _needle_copy(tmp_path)
    before = needle.read_text()
    dry = CliRunner().invoke(build(), ["fbg", "calibrate", str(jig), "--needle", str(needle)])
    assert dry.exit_code == 0, dry.stderr
    assert "validation_error_per_m:" in dry.stdout
    assert "distance_from_tip_mm=10.0" in dry.stdout
    assert needle.read_text() == before  # nothing written without --write
    result = CliRunner().invoke(
        build(),
        [
            *("fbg", "calibrate", str(jig), "--needle", str(needle)),
            *("--write", "--fit-weights", "--json"),
        ],
    )
    assert result.exit_code == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["insertions"] == 98  # 2 straight + 12 curvatures x 4 orientations x 2
    assert report["written"] is True
    assert report["validation_curvatures_per_m"]  # every third curvature held out
    assert not set(report["validation_curvatures_per_m"]) & set(
        report["calibration_curvatures_per_m"]
    )
    assert all(row["mean"] < 0.01 for row in report["validation_error_per_m"])  # 1/m
    assert sum(report["fitted_weights"]) == pytest.approx(1.0, abs=1e-3)
    cal = load_needle(needle)
    assert isinstance(cal, FbgNeedleConfig)
    assert cal.weights == pytest.approx(report["fitted_weights"], abs=1e-4)
    # the written calibration reads fresh peaks of the same needle at a curvature it never saw
    from backend.models import fbg

    k_true = np.array([[0.0007, -0.0011], [0.0009, 0.0002], [-0.0004, 0.0012], [0.001, 0.001]])
    lam = _sim_physics().wavelengths_nm(k_true[None].copy(), np.array([26.0]))[0]
    assert cal.reference is not None
    k = fbg.curvatures_per_m(lam, cal.reference, cal.calibration) * 1e-3
    assert k == pytest.approx(k_true, abs=3e-6)


def test_fbg_calibrate_cli_refuses_what_does_not_fit(tmp_path: Path) -> None:
    jig, needle = _jig_csv(tmp_path), _needle_copy(tmp_path)
    runner = CliRunner()
    notched = runner.invoke(
        build(), ["fbg", "calibrate", str(jig), "--needle", str(NEEDLES / "fs1.yaml")]
    )
    assert notched.exit_code == 2
    assert "is a notched needle, not an FBG needle" in notched.stderr
    lines = jig.read_text().splitlines()
    three_areas = tmp_path / "three.csv"  # the needle has four
    keep = [0, 1] + [
        i for i, c in enumerate(lines[0].split(",")) if c.startswith("ch") and not c.endswith("aa4")
    ]
    three_areas.write_text(
        "\n".join(",".join(line.split(",")[i] for i in keep) for line in lines) + "\n"
    )
    wrong = runner.invoke(build(), ["fbg", "calibrate", str(three_areas), "--needle", str(needle)])
    assert wrong.exit_code == 2
    assert "3 channels x 3 areas, but" in wrong.stderr
    assert "has 3 x 4" in wrong.stderr
    broken = tmp_path / "broken.csv"
    broken.write_text("\n".join([*lines[:3], lines[3].replace(lines[3].split(",")[4], "abc")]))
    bad = runner.invoke(build(), ["fbg", "calibrate", str(broken), "--needle", str(needle)])
    assert bad.exit_code == 2
    assert "line 4: a value is not a number" in bad.stderr


def test_fbg_json_cli_round_trip(tmp_path: Path) -> None:
    out = tmp_path / "needle.json"
    exported = CliRunner().invoke(
        build(), ["fbg", "export-json", str(NEEDLES / "fbg-3ch-4aa.yaml"), "--out", str(out)]
    )
    assert exported.exit_code == 0, exported.stderr
    data = json.loads(out.read_text())
    assert data["Sensor Locations"] == {"1": 190.0, "2": 170.0, "3": 135.0, "4": 100.0}
    assert data["Emod"] == pytest.approx(83e3)  # N/mm^2, the package's unit
    back_yaml = tmp_path / "back.yaml"
    imported = CliRunner().invoke(
        build(), ["fbg", "import-json", str(out), "--out", str(back_yaml)]
    )
    assert imported.exit_code == 0, imported.stderr
    assert "4 active areas, 3 channels" in imported.stdout
    back = load_needle(back_yaml)
    assert isinstance(back, FbgNeedleConfig)
    assert back.distances_from_tip_mm == FBG.distances_from_tip_mm
    assert np.allclose(back.calibration, FBG.calibration)
    assert back.weights == pytest.approx(FBG.weights)
    assert back.reference_wavelengths_nm == FBG.reference_wavelengths_nm


def test_fbg_json_cli_errors_say_why(tmp_path: Path) -> None:
    runner = CliRunner()
    garbled = tmp_path / "garbled.json"
    garbled.write_text("{not json")
    r = runner.invoke(build(), ["fbg", "import-json", str(garbled), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2
    assert "garbled.json" in r.stderr
    assert "Expecting property name" in r.stderr
    assert not (tmp_path / "x").exists()
    foreign = tmp_path / "foreign.json"
    foreign.write_text(json.dumps({"length": 200}))
    r = runner.invoke(build(), ["fbg", "import-json", str(foreign), "--out", str(tmp_path / "x")])
    assert r.exit_code == 2
    assert "not a needle-shape-sensing calibration file" in r.stderr
    r = runner.invoke(
        build(), ["fbg", "export-json", str(NEEDLES / "fs1.yaml"), "--out", str(tmp_path / "y")]
    )
    assert r.exit_code == 2
    assert "not an FBG needle" in r.stderr
    assert not (tmp_path / "y").exists()


def test_fbg_json_round_trip_through_needle_shape_sensing(tmp_path: Path) -> None:
    """Our export loads in the reference package with the same geometry, weights and reference,
    and reads the same curvatures from the same peaks; what the package saves imports back."""
    pytest.importorskip("needle_shape_sensing")
    import warnings

    from needle_shape_sensing.sensorized_needles import FBGNeedle

    from backend.models import fbg

    out = tmp_path / "ours.json"
    exported = CliRunner().invoke(
        build(), ["fbg", "export-json", str(NEEDLES / "fbg-3ch-4aa.yaml"), "--out", str(out)]
    )
    assert exported.exit_code == 0, exported.stderr
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        theirs = FBGNeedle.load_json(str(out))
    assert theirs.num_channels == 3
    assert theirs.num_activeAreas == 4
    assert list(theirs.sensor_location) == [190.0, 170.0, 135.0, 100.0]  # from the base
    assert [theirs.weights[loc] for loc in (190.0, 170.0, 135.0, 100.0)] == pytest.approx(
        [a.weight for a in FBG.active_areas]
    )
    assert FBG.reference is not None
    assert np.asarray(theirs.ref_wavelengths) == pytest.approx(FBG.reference.ravel())  # ch-major
    # the same peaks, warmed by 3.5 C, through both pipelines
    k_true = np.array([[0.0012, -0.0003], [0.0008, 0.0004], [0.0005, -0.0009], [0.0002, 0.0006]])
    lam = _sim_physics().wavelengths_nm(k_true[None].copy(), np.array([25.5]))[0]
    ours = fbg.curvatures_per_m(lam, FBG.reference, FBG.calibration)  # (areas, 2), 1/m
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        k_theirs = np.asarray(theirs.curvatures_raw(lam.ravel()))  # (2, areas), 1/m
    assert np.abs(k_theirs.T - ours).max() < 1e-9
    assert ours * 1e-3 == pytest.approx(k_true, abs=3e-6)  # and both are right
    saved = tmp_path / "theirs.json"
    theirs.save_json(str(saved))
    back_yaml = tmp_path / "theirs.yaml"
    imported = CliRunner().invoke(
        build(), ["fbg", "import-json", str(saved), "--out", str(back_yaml)]
    )
    assert imported.exit_code == 0, imported.stderr
    back = load_needle(back_yaml)
    assert isinstance(back, FbgNeedleConfig)
    assert back.distances_from_tip_mm == FBG.distances_from_tip_mm
    assert np.allclose(back.calibration, FBG.calibration)
    assert back.weights == pytest.approx(FBG.weights)
    assert back.reference is not None
    assert np.allclose(back.reference, FBG.reference, rtol=0, atol=1e-9)
    assert back.youngs_modulus_gpa == pytest.approx(FBG.youngs_modulus_gpa)
    assert back.poisson_ratio == pytest.approx(FBG.poisson_ratio)
