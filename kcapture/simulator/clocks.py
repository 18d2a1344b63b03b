"""Sensor clocks and network timing of the simulated rig.

A sensor's clock runs `s(t) = (1 + drift) t - offset` against world time t (seconds), so
world = sensor + time_offset with `time_offset(t) = offset - drift t`. It captures a frame whenever its
own clock passes `frame_phase + k / fps`. The main sensor's clock is the world clock.
"""

from __future__ import annotations

from typing import Final

import numpy as np

MAX_CLOCK_OFFSET_S: Final = 0.5
MAX_DRIFT_PPM: Final = 50.0
LATENCY_RANGE_S: Final = (0.002, 0.015)  # sensor PC to server, one way, with jitter


def sensor_time(t_world, offset_s: float, drift_ppm: float):
    """Sensor clock reading (s) at world time(s) `t_world` (s)."""
    return (1.0 + drift_ppm * 1e-6) * np.asarray(t_world, dtype=np.float64) - offset_s


def world_time(t_sensor, offset_s: float, drift_ppm: float):
    """World time (s) at which the sensor clock reads `t_sensor` (s); inverse of `sensor_time`."""
    return (np.asarray(t_sensor, dtype=np.float64) + offset_s) / (1.0 + drift_ppm * 1e-6)


def time_offset(t_world: float, offset_s: float, drift_ppm: float) -> float:
    """`world - sensor` at world time `t_world`: the rig.yaml time_offset of that moment (s)."""
    return float(t_world - sensor_time(t_world, offset_s, drift_ppm))


def capture_frames(start: float, duration: float, fps: float, offset_s: float, drift_ppm: float,
                   phase_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames a sensor captures in world time [start, start + duration).

    Returns (k (N,) int64 frame numbers since the clock's zero, used as seq; timestamp_us (N,) int64
    on the sensor clock; t_world (N,) capture times in world seconds).
    """
    s0 = sensor_time(start, offset_s, drift_ppm)
    s1 = sensor_time(start + duration, offset_s, drift_ppm)
    k0 = int(np.ceil((s0 - phase_s) * fps - 1e-9))
    k1 = int(np.ceil((s1 - phase_s) * fps - 1e-9))
    k = np.arange(max(k0, 0), max(k1, 0), dtype=np.int64)
    s = phase_s + k / fps
    timestamp_us = np.round(s * 1e6).astype(np.int64)
    return k, timestamp_us, world_time(timestamp_us * 1e-6, offset_s, drift_ppm)


def latencies(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n,) one-way network latencies in seconds, jittering within LATENCY_RANGE_S."""
    lo, hi = LATENCY_RANGE_S
    # Mostly short, sometimes long: a beta skewed towards the low end.
    return lo + (hi - lo) * rng.beta(1.5, 4.0, n)
