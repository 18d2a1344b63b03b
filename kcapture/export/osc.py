"""OSC 1.0 streaming of fused bodies, encoded by hand (opensoundcontrol.org, spec 1.0).

Per fused frame and body, one OSC bundle (time tag "immediately") holding a message per joint:
`/bodies/{id}/joints/{name} x y z state` with x, y, z float32 world metres and state int32 (1
Inferred, 2 Tracked); missing joints (state 0) are not sent. Joint names are the SDK names
(`SpineBase`, `HandLeft`, ...). All OSC numbers are big-endian.
"""

from __future__ import annotations

import socket
import struct
from typing import Final

import numpy as np

from kcapture.formats.fused import FusedBody, FusedFrame
from kcapture.skeleton import JOINT_NAMES

BUNDLE_TAG: Final = b"#bundle\x00"
IMMEDIATELY: Final = 1  # the OSC time tag meaning "process on arrival"


def osc_string(text: str) -> bytes:
    """An OSC-string: ASCII bytes, a null, padded with nulls to a multiple of 4 bytes."""
    raw = text.encode("ascii") + b"\x00"
    return raw + b"\x00" * (-len(raw) % 4)


def osc_message(address: str, *args: float | int | str) -> bytes:
    """One OSC message; int -> 'i' (int32), float -> 'f' (float32), str -> 's'."""
    if not address.startswith("/"):
        raise ValueError(f"OSC address must start with '/', got {address!r}")
    tags, payload = ",", b""
    for a in args:
        if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, float, str, np.integer, np.floating)):
            raise ValueError(f"OSC argument of unsupported type {type(a).__name__}")
        if isinstance(a, str):
            tags, payload = tags + "s", payload + osc_string(a)
        elif isinstance(a, (int, np.integer)):
            tags, payload = tags + "i", payload + struct.pack(">i", int(a))
        else:
            tags, payload = tags + "f", payload + struct.pack(">f", float(a))
    return osc_string(address) + osc_string(tags) + payload


def osc_bundle(elements: list[bytes], timetag: int = IMMEDIATELY) -> bytes:
    """An OSC bundle of messages (or bundles), each prefixed by its int32 size."""
    return BUNDLE_TAG + struct.pack(">Q", timetag) + b"".join(
        struct.pack(">i", len(e)) + e for e in elements)


def body_messages(body: FusedBody) -> list[bytes]:
    """The `/bodies/{id}/joints/{name} x y z state` messages of one body's present joints."""
    out = []
    for j, name in enumerate(JOINT_NAMES):
        p = body.joints[j]
        if body.state[j] == 0 or not np.all(np.isfinite(p)):
            continue
        out.append(osc_message(f"/bodies/{int(body.id)}/joints/{name}",
                               float(p[0]), float(p[1]), float(p[2]), int(body.state[j])))
    return out


class OscSink:
    """Live sink sending each fused frame as OSC bundles (one per body) over UDP to host:port."""

    def __init__(self, host: str, port: int):
        if not 0 < int(port) < 65536:
            raise ValueError(f"OSC sink: port must be 1-65535, got {port}")
        self.address = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def write(self, frame: FusedFrame) -> None:
        for body in frame.bodies:
            messages = body_messages(body)
            if messages:
                self.sock.sendto(osc_bundle(messages), self.address)

    def close(self) -> None:
        self.sock.close()
