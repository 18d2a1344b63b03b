"""Online time alignment of several sensors' frames into fusion ticks (paper sec. 4.2).

Pure logic with an injected clock: the caller passes each frame with its arrival time on the
collector's monotonic clock (seconds) and calls `advance(now)` when no packet comes. No sockets.

- World time = sensor time + `time_offset` (+ a correction after a detected clock jump).
- Ticks follow the main sensor's frames; where a main frame is lost, or while the main sensor is
  silent, they continue on its 30 Hz grid (a world clock).
- Each tick takes, per sensor, the frame nearest in world time within half a frame (the paper's
  F_max = 1), else that sensor is absent from the tick.
- A tick is emitted when every active sensor has a frame at or past it, or when its deadline
  (`latency_s` after the tick's world time is expected to have arrived) passes. A frame within half a
  frame before the tick counts as "at" it: frames come one period apart, so the sensor's next frame
  would be farther from the tick (this saves up to a frame of latency).
- A sensor silent for more than `inactive_after_s` is inactive (nobody waits for it); its next frame
  makes it active again.
- A clock jump (timestamps that disagree with `seq` by more than `jump_threshold_s`) is re-synchronised
  from `seq` with a warning; a sensor that jumps more than `max_resyncs` times is dropped.
  A sender restart (seq going far back) re-synchronises from the arrival times.

Every decision depends only on the frames pushed and their arrival times (time-driven events are
processed in time order), so a replay of the same packets with the same arrival times gives the same
ticks whatever the polling times: that is what makes `kcapture fuse` equal the live output.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Final

from kcapture.formats.protocol import Frame, seq_delta
from kcapture.formats.rig import Rig

log = logging.getLogger(__name__)

EPS_S: Final = 1e-6  # float slack when comparing world times (one microsecond, the wire resolution)
RESTART_S: Final = 10.0  # a seq step back (or forward) of more than this many seconds of frames is a restart
MAX_SEGMENTS: Final = 8  # clock-correction segments kept per sensor (for reordered frames across a jump)


@dataclass(frozen=True)
class AlignerConfig:
    """fps: nominal frame rate (Hz); latency_s: the wait for late sensors; the rest as in the module doc."""

    fps: float = 30.0
    latency_s: float = 0.050
    inactive_after_s: float = 1.0
    jump_threshold_s: float = 0.25
    max_resyncs: int = 3
    buffer_frames: int = 64
    lag_window_s: float = 2.0

    def __post_init__(self):
        for name in ("fps", "latency_s", "inactive_after_s", "jump_threshold_s", "lag_window_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"AlignerConfig.{name} must be positive, got {getattr(self, name)!r}")
        if self.buffer_frames < 2:
            raise ValueError(f"AlignerConfig.buffer_frames must be at least 2, got {self.buffer_frames}")

    @property
    def period(self) -> float:
        return 1.0 / self.fps


@dataclass(frozen=True, eq=False)
class Tick:
    """One fusion tick. `frames` and `frame_t` (world s) hold the sensors present, by name.

    ready_s: collector time when the tick's content became final (the completing arrival, or the
    deadline); last_arrival_s: arrival of the newest frame used (NaN when none); reason: "complete",
    "deadline", "idle" (every sensor went silent) or "flush" (end of input).
    """

    index: int
    t: float
    frames: dict[str, Frame]
    frame_t: dict[str, float]
    ready_s: float
    last_arrival_s: float
    reason: str


@dataclass(frozen=True)
class TrackStats:
    """Per-sensor counters of the aligner."""

    aligned: int  # frames accepted into the buffer
    late: int  # older than the last emitted tick
    clock_dropped: int  # dropped because the sensor's clock kept jumping
    resyncs: int
    restarts: int
    used: int  # frames that went into a tick
    active: bool


class _Track:
    """One sensor's buffer (sorted by world time) and clock state."""

    def __init__(self, name: str, time_offset: float):
        self.name = name
        self.time_offset = time_offset
        self.times: list[float] = []
        self.items: list[tuple[float, Frame]] = []  # (arrival_s, frame), parallel to times
        self.latest_t = -math.inf
        self.last_arrival: float | None = None
        self.inactive_seen = True  # the inactivity event was already processed (or never active)
        self.segments: list[tuple[int, float]] = []  # (first seq, correction s), oldest first
        self.ref: tuple[int, int] | None = None  # (seq, timestamp_us) of the newest-seq frame
        self.lag: deque[tuple[float, float]] = deque()  # (arrival, arrival - world t), increasing lag
        self.aligned = self.late = self.clock_dropped = self.resyncs = self.restarts = self.used = 0
        self.dropped = False

    def correction(self, seq: int) -> float:
        for first, corr in reversed(self.segments):
            if seq_delta(seq, first) >= 0:
                return corr
        return self.segments[0][1] if self.segments else 0.0

    def lag_min(self, now: float, window: float) -> float:
        while self.lag and self.lag[0][0] < now - window:
            self.lag.popleft()
        return self.lag[0][1] if self.lag else math.inf


@dataclass
class Aligner:
    """Turns frames of the rig's sensors into Ticks. Call `push` per frame, `advance` when idle,
    `flush` at the end of input; each returns the ticks that became due, in time order."""

    rig: Rig
    config: AlignerConfig = field(default_factory=AlignerConfig)

    def __post_init__(self):
        self._tracks = {name: _Track(name, s.time_offset) for name, s in self.rig.sensors.items()}
        self.main = self.rig.world if self.rig.world in self.rig.sensors else next(iter(self.rig.sensors))
        self._pending: deque[float] = deque()
        self._last_t: float | None = None  # world time of the last tick materialised
        self._last_emitted: float | None = None
        self._restart = True
        self._anchor: float | None = None  # world time of the newest main frame
        self._lag_est = math.inf
        self._now = -math.inf
        self._next_event = math.inf  # a lower bound of the next time a sensor goes inactive
        self._lag_mins: dict[str, float] = {}
        self._next_cache: tuple[float, float] | None = None  # (t_prev, next tick time)
        self._count = 0

    # ---- public ----

    def push(self, name: str, frame: Frame, arrival_s: float) -> list[Tick]:
        """Add one decoded frame of sensor `name` that arrived at `arrival_s` (collector clock, s)."""
        arrival_s = float(arrival_s)
        ticks = self.advance(arrival_s)
        tr = self._tracks[name]
        if tr.dropped:
            tr.clock_dropped += 1
            return ticks
        t = self._world_time(tr, frame, arrival_s)
        if tr.dropped:
            tr.clock_dropped += 1
            return ticks
        if tr.inactive_seen and tr.last_arrival is not None:
            log.info("alignment: %s is back after %.1f s", tr.name, arrival_s - tr.last_arrival)
        tr.last_arrival = arrival_s
        tr.inactive_seen = False
        self._next_event = min(self._next_event, arrival_s + self.config.inactive_after_s)
        lag = arrival_s - t
        while tr.lag and tr.lag[-1][1] >= lag:
            tr.lag.pop()
        tr.lag.append((arrival_s, lag))
        # Each sensor's window minimum is refreshed when it sends; the estimate is the least of them.
        self._lag_mins[name] = tr.lag_min(arrival_s, self.config.lag_window_s)
        self._lag_est = min(self._lag_mins.values())
        if self._last_emitted is not None and t < self._last_emitted - EPS_S:
            tr.late += 1
        else:
            i = bisect.bisect_right(tr.times, t)
            tr.times.insert(i, t)
            tr.items.insert(i, (arrival_s, frame))
            if len(tr.times) > self.config.buffer_frames:
                del tr.times[0], tr.items[0]
            tr.latest_t = max(tr.latest_t, t)
            tr.aligned += 1
            if name == self.main:
                self._anchor = t if self._anchor is None else max(self._anchor, t)
                self._next_cache = None  # the next tick may snap to this frame
        if not self._pending and name != self.main and self._active(self._tracks[self.main], arrival_s):
            return ticks  # this frame neither completes a tick nor moves the horizon
        return ticks + self._step(arrival_s)

    def advance(self, now: float) -> list[Tick]:
        """Process the time-driven events up to `now`: deadlines, sensors going inactive."""
        if now <= self._next_event:  # no sensor can have gone silent yet: the common case
            if self._may_be_due(now):
                return self._step(now)
            self._now = max(self._now, now)
            return []
        ticks: list[Tick] = []
        pending = [tr.last_arrival + self.config.inactive_after_s for tr in self._tracks.values()
                   if not tr.inactive_seen and tr.last_arrival is not None]
        events = sorted(e for e in pending if e < now)
        later = [e for e in pending if e >= now]
        self._next_event = min(later) if later else math.inf
        for e in events:
            ticks += self._step(e)
            for tr in self._tracks.values():
                if not tr.inactive_seen and tr.last_arrival + self.config.inactive_after_s <= e:
                    tr.inactive_seen = True
                    log.info("alignment: %s silent for %.1f s, inactive", tr.name,
                             self.config.inactive_after_s)
        ticks += self._step(now)
        return ticks

    def flush(self) -> list[Tick]:
        """Emit every materialised tick and the ones the buffered frames still call for (end of input)."""
        active = [tr for tr in self._tracks.values() if tr.times and not tr.dropped]
        if not active:
            return []
        horizon = max(tr.latest_t for tr in active)
        self._materialise(horizon)
        return [self._emit(self._now, "flush") for _ in range(len(self._pending))]

    def stats(self) -> dict[str, TrackStats]:
        return {name: TrackStats(tr.aligned, tr.late, tr.clock_dropped, tr.resyncs, tr.restarts, tr.used,
                                 self._active(tr, self._now))
                for name, tr in self._tracks.items()}

    # ---- clock ----

    def _world_time(self, tr: _Track, frame: Frame, arrival_s: float) -> float:
        """World time of a frame (s), detecting clock jumps and restarts from seq and timestamp."""
        seq, ts = frame.seq, frame.timestamp_us
        base = ts * 1e-6 + tr.time_offset
        period = self.config.period
        if tr.ref is None:
            tr.ref = (seq, ts)
            tr.segments = [(seq, 0.0)]
            return base
        d = seq_delta(seq, tr.ref[0])
        if abs(d) * period > RESTART_S:
            tr.restarts += 1
            lag = tr.lag_min(arrival_s, math.inf)
            corr = float(arrival_s - lag - base) if math.isfinite(lag) else 0.0
            log.warning("alignment: %s restarted (seq %d after %d); re-synchronised by arrival time",
                        tr.name, seq, tr.ref[0])
            tr.ref, tr.segments = (seq, ts), [(seq, corr)]
            tr.lag.clear()
            self._clear(tr)
            return base + corr
        if d > 0:
            residual = (ts - tr.ref[1]) * 1e-6 - d * period
            if abs(residual) > self.config.jump_threshold_s:
                tr.resyncs += 1
                if tr.resyncs > self.config.max_resyncs:
                    tr.dropped = True
                    self._clear(tr)
                    log.warning("alignment: %s clock jumped %+.3f s, its %d-th jump: sensor dropped",
                                tr.name, residual, tr.resyncs)
                    return base
                corr = tr.segments[-1][1] - residual
                tr.segments = (tr.segments + [(seq, corr)])[-MAX_SEGMENTS:]
                log.warning("alignment: %s clock jumped %+.3f s at seq %d; re-synchronised from seq",
                            tr.name, residual, seq)
            tr.ref = (seq, ts)
        return base + tr.correction(seq)

    def _clear(self, tr: _Track) -> None:
        self._next_cache = None
        tr.times.clear()
        tr.items.clear()
        tr.latest_t = -math.inf

    # ---- ticks ----

    def _active(self, tr: _Track, now: float) -> bool:
        return (not tr.dropped and tr.last_arrival is not None
                and now <= tr.last_arrival + self.config.inactive_after_s)  # as the event time in advance()

    def _step(self, now: float) -> list[Tick]:
        self._now = max(self._now, now)
        main = self._tracks[self.main]
        clock = now - self._lag_est - self.config.latency_s
        if self._active(main, now):  # the common case, without a pass over every sensor
            self._materialise(max(main.latest_t, clock))
            if not self._pending:
                return []
        inactive_after = self.config.inactive_after_s
        active = [tr for tr in self._tracks.values() if not tr.dropped and tr.last_arrival is not None
                  and now <= tr.last_arrival + inactive_after]  # as _active()
        if not active:
            ticks = [self._emit(now, "idle") for _ in range(len(self._pending))]
            self._restart = True
            return ticks
        if main not in active:
            self._materialise(max(max(tr.latest_t for tr in active), clock))
        half = self.config.period / 2
        ticks = []
        while self._pending:
            t = self._pending[0]
            if all(tr.latest_t >= t - half for tr in active):
                ticks.append(self._emit(now, "complete"))
            elif now >= t + self._lag_est + self.config.latency_s:
                ticks.append(self._emit(t + self._lag_est + self.config.latency_s, "deadline"))
            else:
                break
        return ticks

    def _may_be_due(self, now: float) -> bool:
        """False only when no tick can be emitted or materialised at `now` by the clock alone (no
        deadline reached, the world clock short of the next tick): then `_step(now)` is a no-op."""
        wait = self._lag_est + self.config.latency_s
        if self._pending:
            return self._pending[0] + wait <= now
        return self._restart or self._last_t is None or self._last_t + self.config.period / 2 <= now - wait

    def _materialise(self, horizon: float) -> None:
        if self._restart:
            first = self._first_tick()
            if first is None or first > horizon + EPS_S:
                return
            self._restart = False
            self._pending.append(first)
            self._last_t = first
        while True:
            if self._next_cache is None or self._next_cache[0] != self._last_t:
                self._next_cache = (self._last_t, self._next_tick_time(self._last_t))
            t = self._next_cache[1]
            if t > horizon + EPS_S:
                return
            self._pending.append(t)
            self._last_t = t

    def _first_tick(self) -> float | None:
        main = self._tracks[self.main]
        floor = -math.inf if self._last_emitted is None else self._last_emitted + EPS_S
        if main.times and main.times[-1] >= floor:
            return main.times[bisect.bisect_left(main.times, floor)]
        times = [tr.times[bisect.bisect_left(tr.times, floor)] for tr in self._tracks.values()
                 if tr.times and tr.times[-1] >= floor]
        return min(times) if times else None

    def _next_tick_time(self, t_prev: float) -> float:
        """The main sensor's frame nearest one period after t_prev, or its predicted grid time."""
        period = self.config.period
        target = t_prev + period
        times = self._tracks[self.main].times
        i = bisect.bisect_left(times, t_prev + period / 2 + EPS_S)
        near = [tm for tm in times[i:i + 2] if abs(tm - target) <= period / 2 + EPS_S]
        if near:
            return min(near, key=lambda tm: abs(tm - target))
        if self._anchor is None:
            return target
        t = self._anchor + round((target - self._anchor) / period) * period
        return t if t > t_prev + period / 2 else t + period

    def _emit(self, ready_s: float, reason: str) -> Tick:
        t = self._pending.popleft()
        half = self.config.period / 2 + EPS_S
        frames, frame_t, arrivals = {}, {}, []
        for name, tr in self._tracks.items():
            if tr.dropped or not tr.times:
                continue
            i = bisect.bisect_left(tr.times, t)
            best = min((j for j in (i - 1, i) if 0 <= j < len(tr.times)), key=lambda j: abs(tr.times[j] - t))
            if abs(tr.times[best] - t) <= half:
                arrival, frame = tr.items[best]
                frames[name], frame_t[name] = frame, tr.times[best]
                arrivals.append(arrival)
                tr.used += 1
            cut = bisect.bisect_left(tr.times, t - EPS_S)
            if cut:
                del tr.times[:cut], tr.items[:cut]
        tick = Tick(self._count, t, frames, frame_t, ready_s, max(arrivals) if arrivals else math.nan, reason)
        self._count += 1
        self._last_emitted = t
        return tick
