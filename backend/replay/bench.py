"""A recorded session's bench, rebuilt to replay it.

The session carries the files its bench was made of (``Bench.referenced_files``: the bench
file, its needle, the observer's plant, each FBG estimator's needle, attached as
``role/reference``). A replay bench is that bench file, or another one given for a re-run with
new parameters, with every device's backend replaced by the replaying one of its kind, no
emulators and no twin (there is no simulated world behind a recording: what the session holds
is all there is), and the files it names pointed at absolute paths (the attachments written out,
or the given file's neighbours).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml
from mcap.reader import make_reader

from backend.config import Bench, ConfigError, load_bench
from backend.replay.devices import BACKENDS, replay_registry
from hardware.protocols import DeviceKind

ROLES = ("bench", "needle", "calibration", "estimator-needle")


class ReplayBenchError(ValueError):
    """The session (or the bench file given) cannot make a replay bench; says why."""


def attachments(session: Path) -> dict[str, bytes]:
    """The session's attached files by name (``role/reference``)."""
    try:
        with session.open("rb") as f:
            return {a.name: a.data for a in make_reader(f).iter_attachments()}
    except OSError as exc:
        raise ReplayBenchError(f"{session}: cannot read: {exc.strerror or exc}") from None
    except Exception as exc:  # the mcap reader's errors on a damaged file
        raise ReplayBenchError(
            f"{session}: cannot read its attachments ({exc}); if the recording did not finish, "
            f"run `needlebench recording repair {session}`"
        ) from None


def _safe_name(reference: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", reference).strip("_") or "file"


def unpack(session: Path, out_dir: Path) -> tuple[Path, dict[tuple[str, str], Path]]:
    """Write the session's files under ``out_dir``; the bench file and, by (role, reference),
    the files it names."""
    files = attachments(session)
    benches = [n for n in files if n.startswith("bench/")]
    if not benches:
        raise ReplayBenchError(
            f"{session}: no bench file attached (a session of an older recorder?); give one "
            "with --config"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    placed: dict[tuple[str, str], Path] = {}
    for name, data in files.items():
        role, _, reference = name.partition("/")
        if role not in ROLES or not reference:
            continue
        target = out_dir / role / _safe_name(reference)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
        placed[(role, reference)] = target
    bench_path = placed[("bench", benches[0].partition("/")[2])]
    return bench_path, placed


def replay_data(
    data: dict[str, Any], where: str, resolve: dict[tuple[str, str], Path] | Path
) -> dict[str, Any]:
    """A bench file's content made into a replay bench's. ``resolve``: the directory its files
    are relative to, or the unpacked attachments by (role, reference)."""

    def path_of(role: str, reference: str) -> str:
        if isinstance(resolve, Path):
            return str((resolve / reference).resolve())
        try:
            return str(resolve[(role, reference)].resolve())
        except KeyError:
            raise ReplayBenchError(
                f"{where}: names {reference!r} ({role}), which the session does not carry"
            ) from None

    if not isinstance(data, dict) or not isinstance(data.get("devices"), list):
        raise ReplayBenchError(f"{where}: not a bench file (no device list)")
    out = dict(data)
    out["name"] = f"{data.get('name', 'bench')} (replay)"
    out.pop("twin", None)
    if isinstance(data.get("needle"), str):
        out["needle"] = path_of("needle", data["needle"])
    devices = []
    for i, dev in enumerate(data["devices"]):
        if not isinstance(dev, dict):
            raise ReplayBenchError(f"{where}: devices[{i}] is not a device")
        try:
            backend = BACKENDS[DeviceKind(str(dev.get("kind")))]
        except ValueError:
            raise ReplayBenchError(
                f"{where}: devices[{i}].kind {dev.get('kind')!r} is not a device kind"
            ) from None
        devices.append({k: v for k, v in dev.items() if k != "emulator"} | {"backend": backend})
    out["devices"] = devices
    estimators = []
    for est in data.get("estimators") or []:
        needle = est.get("needle") if isinstance(est, dict) else None
        if isinstance(needle, str):
            estimators.append(est | {"needle": path_of("estimator-needle", needle)})
        else:
            estimators.append(est)
    if "estimators" in data:
        out["estimators"] = estimators
    ctl = data.get("controller")
    if isinstance(ctl, dict) and isinstance(ctl.get("observer"), dict):
        obs = ctl["observer"]
        if isinstance(obs.get("plant_file"), str):
            out["controller"] = ctl | {
                "observer": obs | {"plant_file": path_of("calibration", obs["plant_file"])}
            }
    return out


def replay_bench(session: Path, work_dir: Path, config: Path | None = None) -> Bench:
    """The bench to replay ``session`` on: its own bench file, or ``config`` (a re-run with new
    parameters). Files go under ``work_dir``; errors name the file and the problem."""
    if config is None:
        source, placed = unpack(session, work_dir / "attached")
        resolve: dict[tuple[str, str], Path] | Path = placed
    else:
        source, resolve = config, config.resolve().parent
    try:
        data = yaml.safe_load(source.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ReplayBenchError(f"{source}: cannot read the bench file: {exc}") from None
    where = str(config) if config is not None else f"{session} (attached {source.name})"
    target = work_dir / "replay-bench.yaml"
    work_dir.mkdir(parents=True, exist_ok=True)
    target.write_text(yaml.safe_dump(replay_data(data, where, resolve), sort_keys=False))
    try:
        return load_bench(target, registry=replay_registry())
    except ConfigError as exc:
        raise ReplayBenchError(f"the replay bench of {where} is invalid:\n{exc}") from None
