"""Devices of the sensor PC: one interface (`Device`), a simulated backend and Kinect v2.

`sim` (kcapture.devices.sim) is one sensor of the simulated studio, on the wall clock; `kinect2`
(kcapture.devices.kinect2) is a Kinect v2 on Windows through kinect-next, imported only there.
Linux with libfreenect2 gives IR and depth but no body tracking, so it is not a backend here.
"""

from __future__ import annotations

from kcapture.devices.base import FPS, SCENES, Cue, Device, DeviceError, DeviceInfo, Images

DEVICE_KINDS = ("sim", "kinect2")


def open_device(kind: str, *, sensor_id: int, **options) -> Device:
    """A device of `kind` (DEVICE_KINDS), not yet opened. Options: for sim seed, layout, n_sensors,
    index, people; for kinect2 serial."""
    if kind == "sim":
        from kcapture.devices.sim import SimDevice

        return SimDevice(sensor_id=sensor_id, **options)
    if kind == "kinect2":
        from kcapture.devices.kinect2 import Kinect2Device

        return Kinect2Device(sensor_id=sensor_id, **options)
    raise ValueError(f"device: expected one of {', '.join(DEVICE_KINDS)}, got {kind!r}")


__all__ = [
    "Device",
    "DeviceInfo",
    "DeviceError",
    "Images",
    "Cue",
    "SCENES",
    "FPS",
    "DEVICE_KINDS",
    "open_device",
]
