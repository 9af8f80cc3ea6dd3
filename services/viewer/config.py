"""Viewer settings (env ``HRC_VIEWER_<FIELD>``, flags ``--field-name``); every field has a default."""
from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class ViewerSettings(BaseSettings):
    """Foxglove viewer of the wire: images + keypoints, skeletons, occupancy sets, robot and shield."""

    model_config = SettingsConfigDict(env_prefix="HRC_VIEWER_", extra="ignore")

    mode: Literal["live", "record"] = Field("live", description="live: serve the scene; record: raw wire to MCAP")
    host: str = Field("127.0.0.1", description="Foxglove WebSocket bind address (0.0.0.0 in a container)")
    port: int = Field(8765, ge=0, le=65535, description="Foxglove WebSocket port")
    scene_mcap: str = Field("", description="live: also write the Foxglove scene to this MCAP file")
    out: str = Field("out/wire.mcap", description="record: MCAP file of the raw msgpack wire messages")
    record_keys: str = Field("hrc/**", description="record: key expression to record (e.g. hrc/pose/** for a "
                                                   "tau_mot calibration session, without the camera frames)")
    robot: str = Field("panda", description="robot id of the shield keys")
    image_every: int = Field(1, ge=1, description="forward every n-th camera frame (bandwidth)")
    steps: Literal["all", "ends"] = Field("all", description="occupancy steps drawn: all, or first and last")
    lifetime_s: float = Field(0.5, gt=0.0, description="scene entities vanish this long after their message")
    calibration_retry_s: float = Field(1.0, gt=0.0, description="period of calibration queries (keypoints)")
