"""The gateway's one settings class: a flag given wins, else the environment, else the default."""

from __future__ import annotations

from pydantic import AliasChoices, Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from worker.bus import DEFAULT_ENDPOINT, DEFAULT_PREFIX
from worker.messages import MAX_POINTS
from worker.settings import Endpoints


def _env(name: str, *shared: str) -> AliasChoices:
    """``STACKLSH_GATEWAY_<NAME>``, then the fleet-wide ``STACKLSH_<NAME>`` variables, then the field name."""
    return AliasChoices(f"STACKLSH_GATEWAY_{name.upper()}", *shared, name)


class GatewaySettings(BaseSettings):
    """The gateway's settings, from flags or ``STACKLSH_GATEWAY_*`` environment variables.

    ``connect``, ``prefix``, ``zenoh_config`` and ``log_level`` also read the fleet-wide
    ``STACKLSH_CONNECT``, ``STACKLSH_PREFIX``, ``STACKLSH_ZENOH_CONFIG`` and
    ``STACKLSH_LOG_LEVEL``; the token is ``STACKLSH_API_TOKEN``.
    """

    model_config = SettingsConfigDict(env_prefix="STACKLSH_GATEWAY_")

    #: replaces the endpoints of ``zenoh_config``; a comma-separated list or a JSON list in the environment
    connect: Endpoints = Field(default_factory=lambda: [DEFAULT_ENDPOINT], validation_alias=_env("connect", "STACKLSH_CONNECT"))
    prefix: str = Field(default=DEFAULT_PREFIX, validation_alias=_env("prefix", "STACKLSH_PREFIX"))
    zenoh_config: str | None = Field(default=None, validation_alias=_env("zenoh_config", "STACKLSH_ZENOH_CONFIG"))
    log_level: str = Field(default="INFO", validation_alias=AliasChoices("STACKLSH_LOG_LEVEL", "log_level"))
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
    max_body_bytes: int = Field(default=64 << 20, gt=0, description="bodies over this get 413")
    max_points: int = Field(default=MAX_POINTS, gt=0, description="clouds with more points get 413")
    #: the points of every body being read, decoded or labelled at once (bodies of classify and
    #: train); a request that would go over it gets 429 with Retry-After. Memory grows with it:
    #: about 30 bytes a point held, and one tile's working set for each cloud being labelled.
    max_points_in_flight: int = Field(default=2 * MAX_POINTS, gt=0, description="points in flight at most; over it 429")
    #: clouds with more points are labelled in tiles of about this many points (and a halo of
    #: the model's reach; same labels as whole): a labelling's working set is about 1 kB a point of a tile
    tile_points: int = Field(default=250_000, gt=0)
    #: clouds (or tiles) labelled at once, each on a labelling thread; the rest wait their turn.
    #: The model already runs on every core, so more only adds a working set of memory each
    labelling_slots: int = Field(default=1, gt=0)
    #: a connection whose request headers are not all in within this many seconds of its first byte is closed
    header_timeout_s: float = Field(default=10.0, gt=0)
    #: a request body not all in within this many seconds of its headers gets 408 and its connection is closed
    body_timeout_s: float = Field(default=60.0, gt=0)
    #: a request refused before its body is all in (401, 413, 415, 429, 503) has the rest of its
    #: body read and dropped, up to this many bytes (and within body_timeout_s), before its
    #: connection closes: a client still sending then reads the refusal, not a reset
    linger_bytes: int = Field(default=64 << 20, ge=0, description="bytes of a refused request's body read and dropped before its connection closes")
    query_timeout_s: float = 2.0
    #: how long POST /v1/train waits for the training log to commit a cloud (then 503: not acknowledged)
    log_timeout_s: float = Field(default=10.0, gt=0)
    #: guards POST /v1/train (and classify when guard_classify); unset: open, with a warning
    api_token: str | None = Field(default=None, validation_alias=AliasChoices("STACKLSH_API_TOKEN", "api_token"))
    guard_classify: bool = False
    #: the class table (YAML or JSON) the fleet was started with: what GET /v1/model shows before the fleet's encoding exists
    classes: str | None = Field(default=None, validation_alias=_env("classes", "STACKLSH_CLASSES"))

    #: the viewer (``GET /``): subscribe to the scans and labels on the bus and keep the latest of each sensor
    view: bool = True
    #: the most points the viewer draws of a cloud (more are thinned, evenly, for display only: every point is labelled)
    view_points: int = Field(default=200_000, gt=0)
    #: the most sensors (and clouds shown from POST /v1/classify?show=) the viewer keeps; the one updated longest ago goes first
    view_sensors: int = Field(default=16, gt=0)

    @model_validator(mode="after")
    def _one_cloud_fits_the_budget(self):
        if self.max_points_in_flight < self.max_points:
            raise ValueError(f"max_points_in_flight ({self.max_points_in_flight:,}) must be at least max_points ({self.max_points:,}): a largest cloud could never be taken")
        return self
