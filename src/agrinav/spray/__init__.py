"""The spraying path: boom geometry, weed / rice discrimination with the rice veto, ground memory."""

from .boom import BoomParams, nozzle_footprints, nozzle_offsets
from .discrimination import DiscriminationParams, GroundDetections, rice_veto, spray_command
from .ground_map import GroundMap, GroundMapParams

__all__ = ["BoomParams", "DiscriminationParams", "GroundDetections", "GroundMap", "GroundMapParams",
           "nozzle_footprints", "nozzle_offsets", "rice_veto", "spray_command"]
