"""IMU adapters: raw integer counts from a device at a fixed rate, behind one protocol.

Adding a device (the report's ``updateSensorData(int[] data)`` seam): write a class with the
``ImuSource`` methods that turns the device's bytes into ``RawBlock``s (sample counter and the nine raw
counts ``ax ay az gx gy gz mx my mz``), keep its byte parsing in a pure function tested with byte
vectors, and add its settings model to ``AdapterConfig`` in ``stations.imu.config``. Nothing else in the
station changes. A device whose lines or frames fit the two built-in adapters needs only configuration.
"""

from stations.imu.base import AdapterStats, ImuSource, RawBlock
from stations.imu.config import AdapterConfig, open_imu

__all__ = ["AdapterConfig", "AdapterStats", "ImuSource", "RawBlock", "open_imu"]
