"""The host's settings: one pydantic-settings class, one precedence order.

Precedence, highest first: CLI flag (keyword arguments to :func:`load_settings`)
> environment ``LSCTL_*`` > config file (YAML, ``--config`` or ``LSCTL_CONFIG``)
> defaults. Unsafe combinations are refused at load time: a bind address other
than loopback needs a token.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic import ValidationError as PydanticValidationError
from pydantic_settings import (
    BaseSettings,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    YamlConfigSettingsSource,
)

from common.errors import ValidationError
from common.pydantic_errors import validation_error
from common.wire import validate_stage_id

__all__ = ["Settings", "default_data_dir", "is_loopback", "load_settings", "token_file"]


def default_data_dir() -> Path:
    """Default host data directory: ``$XDG_DATA_HOME/lsctl`` (``~/.local/share/lsctl``)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "lsctl"


def token_file(data_dir: Path) -> Path:
    """Where a host without a configured token keeps the one it generated."""
    return Path(data_dir) / "token"


def is_loopback(bind_host: str) -> bool:
    """True for a loopback address (``127.0.0.0/8``, ``::1``) or ``localhost``."""
    if bind_host == "localhost":
        return True
    try:
        return ipaddress.ip_address(bind_host).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Everything the host service is configured by (SI units, seconds)."""

    model_config = SettingsConfigDict(
        env_prefix="LSCTL_", extra="forbid", frozen=True, yaml_file=None
    )

    bind_host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    zenoh: Annotated[list[str], NoDecode] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    data_dir: Path = Field(default_factory=default_data_dir)
    token: SecretStr | None = None
    host_id: str = Field(default_factory=lambda: f"host-{secrets.token_hex(4)}")
    max_body_bytes: Annotated[int, Field(ge=1024, le=64 * 1024 * 1024)] = 1024 * 1024
    command_timeout_s: Annotated[float, Field(gt=0, le=120)] = 5.0
    deploy_timeout_s: Annotated[float, Field(gt=0, le=300)] = 30.0
    offline_after_s: Annotated[float, Field(gt=0, le=60)] = 1.5
    run_wait_s: Annotated[float, Field(gt=0, le=600)] = 20.0
    telemetry_rate_hz: Annotated[float, Field(gt=0, le=1000)] = 50.0
    telemetry_buffer_s: Annotated[float, Field(gt=0, le=600)] = 60.0  # per SSE client, per stage
    telemetry_replay_s: Annotated[float, Field(ge=0, le=600)] = 30.0  # history for Last-Event-ID
    log_level: str = "info"
    # How long another thread may hold the GIL before the event loop gets it [µs].
    # Python's 5 ms default put that much on a request's latency whenever the
    # telemetry worker or a metrics thread held it.
    switch_interval_us: Annotated[float, Field(ge=10, le=5000)] = 500.0
    # SCHED_FIFO priority of the command path (the event loop's thread, Zenoh's threads,
    # the telemetry worker) when permitted, as the target's Zenoh threads; null: an
    # ordinary process. Batch work (metrics, reports, tune jobs) never gets it.
    rt_priority: Annotated[int, Field(ge=1, le=99)] | None = 1
    zenoh_config: Path | None = None  # Zenoh JSON5 file the session starts from (TLS, ACL)

    @field_validator("zenoh", mode="before")
    @classmethod
    def _split_endpoints(cls, value: Any) -> Any:
        if isinstance(value, str):
            return [v.strip() for v in value.split(",") if v.strip()]
        return value

    @field_validator("zenoh")
    @classmethod
    def _check_endpoints(cls, value: list[str]) -> list[str]:
        if not value:
            raise ValueError("at least one Zenoh endpoint is needed (e.g. tcp/127.0.0.1:7447)")
        for ep in value:
            if "/" not in ep:
                raise ValueError(f"Zenoh endpoint {ep!r} must look like tcp/127.0.0.1:7447")
        return value

    @field_validator("host_id")
    @classmethod
    def _check_host_id(cls, value: str) -> str:
        validate_stage_id(value)
        return value

    @model_validator(mode="after")
    def _refuse_open_bind_without_token(self) -> Settings:
        if not is_loopback(self.bind_host) and self.token is None:
            raise ValueError(
                f"bind_host {self.bind_host!r} is not loopback: set a token "
                "(LSCTL_TOKEN or 'token' in the config file) to listen there"
            )
        if self.token is not None and len(self.token.get_secret_value()) < 8:
            raise ValueError("token must be at least 8 characters")
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, YamlConfigSettingsSource(settings_cls))


def load_settings(config_file: str | Path | None = None, **overrides: Any) -> Settings:
    """Build the settings from flags, environment, config file and defaults.

    Parameters
    ----------
    config_file : path, optional
        YAML file of settings (keys as the :class:`Settings` fields); default
        ``$LSCTL_CONFIG`` if set.
    **overrides
        CLI flags; ``None`` values mean "not given" and are dropped.

    Raises
    ------
    ValidationError
        A setting is out of range, unknown, or the combination is unsafe.
    """
    path = config_file or os.environ.get("LSCTL_CONFIG")
    cls: type[Settings] = Settings
    if path:
        if not Path(path).is_file():
            raise ValidationError(f"config file {str(path)!r} does not exist", field="config")
        cls = type(
            "FileSettings",
            (Settings,),
            {"model_config": {**Settings.model_config, "yaml_file": str(path)}},
        )
    given = {k: v for k, v in overrides.items() if v is not None}
    try:
        return cls(**given)
    except PydanticValidationError as err:
        raise validation_error(err, "settings") from err
