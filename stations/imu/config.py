"""Which adapter a slot uses is configuration: its ``kind`` and the port URL."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from stations.imu.base import ImuSource
from stations.imu.framed import FramedImu, FrameFormat
from stations.imu.line import LineFormat, LineImu

AdapterConfig = Annotated[LineFormat | FrameFormat, Field(discriminator="kind")]


def open_imu(port: str, adapter: LineFormat | FrameFormat) -> ImuSource:
    if isinstance(adapter, LineFormat):
        return LineImu(port, adapter)
    return FramedImu(port, adapter)
