"""Metrics of skeleton streams against ground truth or against each other, and readers of
real multi-Kinect recordings used to check them.
"""
