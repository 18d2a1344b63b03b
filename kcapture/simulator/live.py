"""The simulated rig in live mode: every sensor's datagrams in the order a server would receive them.

`kcapture.live.sender.SimulatedSensors` sends this stream over UDP in real time.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from kcapture.formats.protocol import Frame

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
        yield send_t, name, frame
