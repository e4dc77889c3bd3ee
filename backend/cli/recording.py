"""``needlebench recording ...``: work on recorded sessions."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from backend.cli.common import emit, fail
from backend.recording.export import ExportError, export_session
from backend.recording.repair import repair as repair_file

app = typer.Typer(no_args_is_help=True, help="Work on recorded sessions (MCAP).")


class TableFormat(StrEnum):
    csv = "csv"
    parquet = "parquet"


@app.command("repair")
def repair(
    file: Annotated[Path, typer.Argument(help="an unfinished session (.mcap)")],
    out: Annotated[
        Path | None, typer.Option("--out", help="where to write (default FILE.repaired.mcap)")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Recover a session a crash or a kill left unfinished: every record up to the last
    complete one, into a complete file (the original is left as it is)."""
    target = out or file.with_name(file.stem + ".repaired.mcap")
    try:
        report = repair_file(file, target)
    except (FileNotFoundError, FileExistsError) as exc:
        raise fail(str(exc)) from None
    emit(report.as_dict(), as_json)


@app.command("export")
def export(
    file: Annotated[Path, typer.Argument(help="a session (.mcap)")],
    fmt: Annotated[TableFormat, typer.Option("--format", help="table format")] = TableFormat.csv,
    topics: Annotated[
        list[str] | None,
        typer.Option(
            "--topics",
            help="a topic or a glob (devices/*); repeat it or separate by commas (default: all)",
        ),
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="output folder (default FILE-stem-export/)")
    ] = None,
    images: Annotated[
        bool, typer.Option("--images", help="also write the ultrasound frames as image files")
    ] = False,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="replace tables an earlier export wrote")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """One table per topic for analysis: times, sequence, then the message flattened
    (``tools.distal.position_mm.0``). Malformed messages are counted, listed and skipped."""
    target = out or file.with_name(file.stem + "-export")
    wanted = [t.strip() for arg in topics or () for t in arg.split(",") if t.strip()]
    try:
        report = export_session(
            file,
            target,
            "parquet" if fmt is TableFormat.parquet else "csv",
            wanted or None,
            images=images,
            overwrite=overwrite,
        )
    except (ExportError, FileNotFoundError) as exc:
        raise fail(str(exc)) from None
    emit(report.as_dict(), as_json)
