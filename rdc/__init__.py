"""Rigid Depth Constructor: depth and odometry ground truth for your own scene."""

__version__ = "0.1.0"
