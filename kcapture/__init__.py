"""kcapture: a motion capture workstation built from several Kinect v2 sensors."""

__version__ = "0.1.0"
