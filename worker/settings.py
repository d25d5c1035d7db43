"""One settings class per process: a flag given wins, else the environment variable
(``STACKLSH_<FIELD>``, e.g. ``STACKLSH_CONNECT``, ``STACKLSH_STATE_DIR``), else the default.

Lists (``connect``, ``listen``) read from the environment as a comma-separated string or a
JSON list. The gateway's class is :class:`service.settings.GatewaySettings`.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import AliasChoices, BeforeValidator, Field
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from worker.bus import DEFAULT_PREFIX


def _split(value):
    if isinstance(value, str):
        value = value.strip()
        if value.startswith("["):
            import json

            return json.loads(value)
        return [v.strip() for v in value.split(",") if v.strip()]
    return value


Endpoints = Annotated[list[str], NoDecode, BeforeValidator(_split)]


class _Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STACKLSH_", extra="forbid")

    log_level: str = "INFO"


class RouterSettings(_Settings):
    listen: Endpoints = Field(default_factory=list, description="endpoints to listen on")
    config: str | None = Field(default=None, validation_alias=AliasChoices("STACKLSH_ROUTER_CONFIG", "config"), description="a Zenoh router config (JSON5)")


class BusSettings(_Settings):
    #: empty: the --zenoh-config file's endpoints, or tcp/127.0.0.1:7447 without a file
    connect: Endpoints = Field(default_factory=list, description="router endpoints")
    zenoh_config: str | None = None
    prefix: str = DEFAULT_PREFIX


class LearnerSettings(BusSettings):
    role: str = "codes"
    shard: str = "0/1"
    state_dir: str = "state"
    bootstrap: str | None = None
    publish_period: float = 1.0
    publish_updates: int = 2_000_000
    metrics_port: int | None = None
    metrics_host: str = "127.0.0.1"


class LogSettings(BusSettings):
    db: str = Field(default="state/trainlog.sqlite", description="the training log's SQLite file")
    shards: int = Field(default=1, ge=1, description="the fleet's code shards: the log keeps an entry until each of them and the context learner learned it")
    synchronous: str = Field(default="FULL", pattern="^(FULL|NORMAL)$", description="SQLite's synchronous: FULL survives a power cut, NORMAL a crash of any process")
    redeliver_s: float = Field(default=5.0, gt=0, description="seconds after which an entry a learner lacks goes out again")
    classes: str | None = None
    metrics_port: int | None = None
    metrics_host: str = "127.0.0.1"


class HasherSettings(BusSettings):
    member: str = "0/1"
    workers: int = Field(default=2, ge=1, description="threads labelling scans at once; one also learns the labelled clouds")
    bits: int | None = None
    features: str | None = None
    #: "auto" (from the first labelled cloud's point spacing) or a power of two; None: FLEET's
    scale: str | float | None = None
    #: the share of each batch the code learners learn again from their replay sample; None: FLEET's
    online_replay: float | None = Field(default=None, ge=0, le=10)
    classes: str | None = None
    metrics_port: int | None = None
    metrics_host: str = "127.0.0.1"
    ros_labels: bool = Field(default=False, description="also answer every scan as a PointCloud2 on labels/{sensor}/ros")
    max_scan_age_s: float = Field(default=2.0, ge=0, description="a scan that waited longer is answered with status too_old, not labelled (0: never)")
    order_hold_s: float = Field(default=2.5, ge=0, description="how long a scan's answer waits at most for the earlier scans' of its sensor, so that each sensor's answers come in order (0: as they are done)")


class UpSettings(_Settings):
    listen: str = "tcp/127.0.0.1:7447"
    http: str = "127.0.0.1:8000"
    prefix: str = DEFAULT_PREFIX
    state_dir: str = "state"
    model: str | None = None
    #: None: the shards of the learners' state files in ``state_dir``, else 1 (one host gains
    #: nothing from more: every shard gets and checks every row of the Hamming balls, and one
    #: learner's SGD runs on all the host's cores anyway)
    shards: int | None = Field(default=None, ge=1)
    hashers: int = Field(default=1, ge=1)
    bits: int | None = None
    features: str | None = None
    scale: str | float | None = None
    online_replay: float | None = Field(default=None, ge=0, le=10)
    classes: str | None = None
    metrics_base: int = 9101
    #: the workers' metrics endpoints listen here (default: the host of ``http``)
    metrics_host: str | None = None
    ros_labels: bool = False
    #: user/password and access control by role on the router (worker.closedbus), files under state_dir/bus
    closed_bus: bool = False
    #: the children forked from the supervisor once it has imported their modules
    #: (worker.supervisor.Preloaded); False: each child a fresh interpreter
    preload: bool = True


def from_args(cls, args, **extra):
    """``cls`` from the flags given (argparse leaves the others None) and the environment."""
    given = {k: v for k, v in vars(args).items() if v is not None and k in cls.model_fields}
    return cls(**given, **extra)
