"""Runtime settings of the server process: which bench file, where to listen."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, SecretStr

PROJECT_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = Path("configs/sim.yaml")


def find_project_file(path: Path) -> Path:
    """A path as given if it exists (relative to the working directory), else relative to the
    project checkout, so ``needlebench serve`` works from any directory."""
    if path.is_absolute() or path.exists():
        return path
    candidate = PROJECT_ROOT / path
    return candidate if candidate.exists() else path


class Settings(BaseModel):
    model_config = ConfigDict(frozen=True)

    config: Path = DEFAULT_CONFIG
    host: str | None = Field(None, description="overrides the bench file's server.host")
    port: int | None = Field(None, ge=0, le=65535)
    viser_port: int | None = Field(None, ge=0, le=65535)
    static_dir: Path = Path("frontend_static")
    viz: bool = True
    log_level: str = "info"
    # ``serve --generate-token``: an admin token for this run only (backend/api/access.py)
    run_token: SecretStr | None = None
    # a served replay (``needlebench replay``): the session, and how it starts; ``config`` is
    # then its replay bench
    replay: Path | None = None
    replay_rate: float = 1.0
    replay_loop: bool = False
    replay_paused: bool = False

    def config_path(self) -> Path:
        return find_project_file(self.config)

    def static_path(self) -> Path:
        return find_project_file(self.static_dir)
