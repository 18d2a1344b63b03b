"""A thin sender for the sensor PC (Windows, Kinect SDK v2, PyKinect2): body frames -> datagrams.

    python -m kcapture.pykinect_sender --to 192.168.1.10:9750 --sensor-id 1

`pykinect2` is imported only when the sender runs; `body_frame_to_frame`, the mapping from the SDK's
body frame to a `protocol.Frame`, is a pure function of objects with PyKinect2's attribute layout:
`frame.relative_time` (100 ns ticks) and `frame.bodies[i].is_tracked / .tracking_id /
.joints[j].Position.x|y|z / .joints[j].TrackingState`. Positions are Kinect camera space (metres,
+X to the sensor's left, +Y up, +Z forward), which is the sensor frame of the protocol as is.
"""

from __future__ import annotations

import argparse
import math
import socket
import sys
import time

import numpy as np

from kcapture.formats.protocol import Frame, encode
from kcapture.skeleton import MAX_BODIES, N_JOINTS

TICKS_PER_US = 10  # the SDK's TIMESPAN unit is 100 ns


def body_frame_to_frame(body_frame, sensor_id: int, seq: int, fallback_us: int | None = None) -> Frame:
    """The tracked bodies of a PyKinect2 body frame as a protocol Frame.

    timestamp_us is the frame's `relative_time` / 10 (the SDK's 100 ns ticks), or `fallback_us` when
    the binding does not expose it. A joint with a non-finite coordinate is sent NotTracked at 0.
    """
    ticks = getattr(body_frame, "relative_time", None)
    if ticks is None and fallback_us is None:
        raise ValueError("body frame has no relative_time and no fallback timestamp was given")
    timestamp_us = int(ticks) // TICKS_PER_US if ticks is not None else int(fallback_us)
    tracked = [b for b in (body_frame.bodies if body_frame.bodies is not None else ())
               if b is not None and b.is_tracked][:MAX_BODIES]
    ids = np.array([int(b.tracking_id) for b in tracked], np.uint64)
    positions = np.zeros((len(tracked), N_JOINTS, 3))
    states = np.zeros((len(tracked), N_JOINTS), np.uint8)
    for k, body in enumerate(tracked):
        for j in range(N_JOINTS):
            joint = body.joints[j]
            p = (joint.Position.x, joint.Position.y, joint.Position.z)
            if all(math.isfinite(v) for v in p):
                positions[k, j] = p
                states[k, j] = min(int(joint.TrackingState), 2)
    return Frame(sensor_id, seq, timestamp_us, tracking_ids=ids, positions=positions, states=states)


def run_sender(address: tuple[str, int], sensor_id: int) -> int:  # pragma: no cover - needs a Kinect
    """Send every new body frame of the local Kinect to `address` until Ctrl-C; returns frames sent."""
    try:
        from pykinect2 import PyKinectRuntime, PyKinectV2
    except ImportError as e:
        raise SystemExit(f"pykinect_sender: needs pykinect2 on Windows with the Kinect SDK v2 ({e})") from e
    kinect = PyKinectRuntime.PyKinectRuntime(PyKinectV2.FrameSourceTypes_Body)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    seq = 0
    try:
        while True:
            if kinect.has_new_body_frame():
                frame = kinect.get_last_body_frame()
                if frame is not None:
                    data = encode(body_frame_to_frame(frame, sensor_id, seq, time.monotonic_ns() // 1000))
                    sock.sendto(data, address)
                    seq += 1
            else:
                time.sleep(0.002)
    except KeyboardInterrupt:
        return seq
    finally:
        sock.close()
        kinect.close()


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - needs a Kinect
    from kcapture.commands.args import host_port

    p = argparse.ArgumentParser(prog="python -m kcapture.pykinect_sender",
                                description="Send the local Kinect v2's bodies to a kcapture collector.")
    p.add_argument("--to", type=host_port, required=True, metavar="HOST:PORT")
    p.add_argument("--sensor-id", type=int, required=True)
    args = p.parse_args(argv)
    sent = run_sender(args.to, args.sensor_id)
    print(f"pykinect_sender: sent {sent} frames", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
