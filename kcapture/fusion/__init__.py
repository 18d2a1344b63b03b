"""Joint-level fusion: the interface every fusion mode implements, and the registry of modes.

The collector (live) and `kcapture fuse` (offline) hand a Fuser one tick at a time: the bodies
each sensor reported for that tick, already mapped into the world frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from kcapture.errors import UsageError
from kcapture.formats.fused import FusedFrame
from kcapture.formats.rig import Rig


@dataclass(frozen=True, eq=False)
class SensorView:
    """One sensor's bodies at one fusion tick, in the world frame.

    tracking_ids (B,) uint64; joints (B, 25, 3) world metres; states (B, 25) uint8;
    t is the frame's world time (s); T_world_from_sensor (4, 4) locates the sensor for
    weights that depend on distance or viewing angle.
    """

    sensor_id: int
    name: str
    t: float
    tracking_ids: np.ndarray
    joints: np.ndarray
    states: np.ndarray
    T_world_from_sensor: np.ndarray


class Fuser(Protocol):
    """A fusion mode. `step` is called once per tick in time order; it may keep state."""

    def step(self, frame: int, t: float, views: list[SensorView]) -> FusedFrame: ...


def _mean(rig: Rig) -> Fuser:
    from kcapture.fusion.mean import MeanFuser

    return MeanFuser(rig)


def _paper(rig: Rig) -> Fuser:
    from kcapture.fusion.paper import PaperFuser

    return PaperFuser(rig)


def _robust(rig: Rig, limb_chains: bool | None = None) -> Fuser:
    from kcapture.fusion.robust import RobustFuser, RobustOptions

    options = RobustOptions() if limb_chains is None else RobustOptions(limb_chains=limb_chains)
    return RobustFuser(rig, options, intrinsics=rig.intrinsics_found())


FUSERS: dict[str, Callable[[Rig], Fuser]] = {"mean": _mean, "paper": _paper, "robust": _robust}


def make_fuser(name: str, rig: Rig, *, limb_chains: bool | None = None,
               rig_correction: str | None = None) -> Fuser:
    """The fusion mode called `name` for `rig`; ValueError names the known modes. limb_chains: the
    robust mode takes each arm and leg from one view where the views disagree (`--limb-chains`;
    None: RobustOptions' default, on; False: off).
    rig_correction: the online rig correction around it (`kcapture.fusion.rigcorrection`): off,
    monitor, auto or on; None is the default, auto (estimated and reported, applied when trusted)."""
    from kcapture.fusion.rigcorrection import with_rig_correction

    if name not in FUSERS:
        raise ValueError(f"unknown fusion mode {name!r} (known: {', '.join(FUSERS)})")
    if limb_chains is not None and name == "robust":
        return with_rig_correction(_robust(rig, limb_chains=limb_chains), rig, rig_correction)
    if limb_chains:
        raise UsageError(f"--limb-chains goes with the robust fusion, not {name}")
    return with_rig_correction(FUSERS[name](rig), rig, rig_correction)
