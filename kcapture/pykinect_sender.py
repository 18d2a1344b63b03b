"""Retired: the PyKinect2 sender of the sensor PC. It fails loudly, never silently.

PyKinect2 cannot run on kcapture's Python and numpy (0.1.0 fails at import on Python >= 3.10, its
master calls `ctypes.pythonapi.PyObject_AsWriteBuffer` and `numpy.object`, both gone, inside a bare
`except: pass` of its frame thread, so a sender would sit silent). The sensor PC runs
`kcapture agent --device kinect2` instead (kinect-next, the `kcapture[kinect]` extra; docs/studio.md).
"""

from __future__ import annotations

import sys

RETIRED = ("kcapture.pykinect_sender is retired (PyKinect2 does not run on Python >= 3.10): run "
           "`kcapture agent --device kinect2` on the sensor PC instead (pip install 'kcapture[kinect]'; "
           "docs/studio.md)")


def main(argv: list[str] | None = None) -> int:
    print(f"error: {RETIRED}", file=sys.stderr)
    return 1


def __getattr__(name: str):
    raise ImportError(f"{name}: {RETIRED}")


if __name__ == "__main__":
    sys.exit(main())
