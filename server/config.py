"""Server settings: environment variables `VITAMIN_*` (the data root is `VITAMIN_DATA`)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

GIB = 1 << 30


class ServerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VITAMIN_", extra="ignore")

    data: Path = Field(Path("vitamin-data"), description="the data root")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default SQLite file")
    max_upload_bytes: int = Field(64 * GIB, gt=0, description="largest file one upload may be")
    max_manifest_bytes: int = Field(16 << 20, gt=0)
    min_free_bytes: int = Field(
        GIB, ge=0, description="an upload is refused (507) if it would leave less free"
    )
    upload_expiry_days: float = Field(14.0, gt=0, description="unfinished uploads kept this long")
    job_workers: int = Field(2, ge=1, le=64)
    job_lease_s: float = Field(60.0, gt=0)
    job_max_attempts: int = Field(3, ge=1)
    job_cancel_grace_s: float = Field(
        30.0, gt=0, description="a cancelled job that does not stop by then is killed"
    )
    executor: Literal["embedded", "ray"] = Field(
        "embedded", description="where jobs run: a process pool here, or a Ray cluster"
    )
    ray_address: str = Field("auto", description="the Ray cluster: auto, host:port, ray://...")
    cookie_secure: bool = Field(False, description="mark the sign-in cookie Secure (HTTPS)")

    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{self.data.resolve() / 'catalog.sqlite'}"
