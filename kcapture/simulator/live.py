"""The simulated rig in live mode: every sensor's datagrams in the order a server would receive them.

`kcapture.live.sender.SimulatedSensors` sends this stream over UDP in real time. Sequence numbers
come from the sensor's frame clock (`protocol.seq_from_timestamp`, as the senders on sensor PCs
derive them), so frames it captured but did not send are gaps in seq. `Pause`, `ClockJump` and
`Restart` change the stream the way real senders do (`apply_faults`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from kcapture.formats.protocol import Frame, seq_from_timestamp

if TYPE_CHECKING:
    from kcapture.simulator import SimConfig, SimRig


def lost_mask(config: SimConfig, sensor_index: int, n: int, seed: int | None = None,
              start: float = 1.0) -> np.ndarray:
    """(n,) bool: which of a sensor's n datagrams from world time `start` the network loses, at rate
    config.loss; deterministic for (seed or config.seed, sensor_index, start)."""
    seed = config.seed if seed is None else seed
    rng = np.random.default_rng([seed, 4, sensor_index, int(round(start * 1000))])
    return rng.random(n) < config.loss


def live_stream(config: SimConfig, sim_rig: SimRig, duration: float | None = None
                ) -> Iterator[tuple[float, str, Frame]]:
    """(send_world_t, sensor name, Frame) of every sensor in send-time order, lost datagrams left out.

    send_world_t is capture time + network latency (2-15 ms jitter), world seconds: when the datagram
    should leave for a receiver to see it as from the real rig. A caller replays it in real time by
    sleeping until each send time. The take starts at world time TAKE_START_S.
    """
    from kcapture.simulator import TAKE_START_S, simulate_take

    take = simulate_take(config, sim_rig, duration=duration, start=TAKE_START_S)
    events = []
    for i, name in enumerate(sim_rig.names):
        lost = lost_mask(config, i, len(take.frames[name]), start=TAKE_START_S)
        for n, frame in enumerate(take.frames[name]):
            if not lost[n]:
                events.append((float(take.arrival_world_t[name][n]), i, n, name, frame))
    events.sort(key=lambda e: e[:3])
    for send_t, _, _, name, frame in events:
        seq = seq_from_timestamp(frame.timestamp_us, config.fps)  # what a sender on the sensor PC sends
        yield send_t, name, frame if frame.seq == seq else replace(frame, seq=seq)


# ---- what real senders do to their stream (issue 14): variants of one interface ----


@dataclass(frozen=True)
class Pause:
    """The senders of `sensors` send nothing in world send time [start, end) (a pause between two
    activities, or one sender's stall); their sensors' clocks run on, so seq and timestamp_us resume
    where the frame clock is."""

    sensors: tuple[str, ...]
    start: float
    end: float

    def apply(self, events: list[tuple[float, str, Frame]]) -> list[tuple[float, str, Frame]]:
        return [e for e in events if not (e[1] in self.sensors and self.start <= e[0] < self.end)]


@dataclass(frozen=True)
class ClockJump:
    """From world send time `at`, sensor `sensor`'s timestamps jump by `shift_s` (its seq runs on)."""

    sensor: str
    at: float
    shift_s: float

    def apply(self, events: list[tuple[float, str, Frame]]) -> list[tuple[float, str, Frame]]:
        shift_us = round(self.shift_s * 1e6)
        return [(t, n, replace(f, timestamp_us=max(0, f.timestamp_us + shift_us)))
                if n == self.sensor and t >= self.at else (t, n, f) for t, n, f in events]


@dataclass(frozen=True)
class Restart:
    """From world send time `at`, sensor `sensor`'s sender restarts: its clock starts again from
    `clock_s` and seq from that clock (`seq_from_timestamp`), as after a sensor-PC reboot."""

    sensor: str
    at: float
    clock_s: float = 0.0
    fps: float = 30.0

    def apply(self, events: list[tuple[float, str, Frame]]) -> list[tuple[float, str, Frame]]:
        first = next((f.timestamp_us for t, n, f in events if n == self.sensor and t >= self.at), None)
        if first is None:
            return events
        out = []
        for t, n, f in events:
            if n == self.sensor and t >= self.at:
                ts = f.timestamp_us - first + round(self.clock_s * 1e6)
                f = replace(f, seq=seq_from_timestamp(ts, self.fps), timestamp_us=ts)
            out.append((t, n, f))
        return out


def apply_faults(events: list[tuple[float, str, Frame]], faults) -> list[tuple[float, str, Frame]]:
    """`live_stream` events with each fault applied in turn (Pause, ClockJump, Restart)."""
    events = list(events)
    for fault in faults:
        events = fault.apply(events)
    return events
