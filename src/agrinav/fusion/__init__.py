"""LiDAR / camera fusion: the camera's ground projection (the bridge's world-coordinate mechanism)."""

from .camera import CameraParams, GroundCamera

__all__ = ["CameraParams", "GroundCamera"]
