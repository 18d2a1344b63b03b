"""Calibration of the rig: board detection, intrinsics (Zhang), extrinsics from the world board,
depth registration (ICP) and time synchronisation from the calibration motion.
"""
