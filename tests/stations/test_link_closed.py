"""A station closing while its run thread still publishes gets the project's BusError, never a raw Zenoh error."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import zenoh

from shared.errors import BusError
from shared.wire.messages import GimbalState, Pose
from stations.link import StationLink


def test_publishing_after_close_raises_bus_error(client: Callable[[], zenoh.Session]) -> None:
    pub = StationLink(client(), "line-a", "st1")
    state = GimbalState(station="st1", run_id=None, target=Pose(), reported=Pose(), moving=False, step=0, steps=1,
                        progress=0.0, phase="idle", t_s=0.0)
    pub.state(state)
    pub.close()
    with pytest.raises(BusError, match="station st1: publishing"):
        pub.state(state)
