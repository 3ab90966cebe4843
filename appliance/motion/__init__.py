"""Motion core shared by the box and the workstation: BVH, quaternions, skeletons, kinematics."""

from ..errors import BvhError
from .bvh import POSITION_MODES, load_bvh, save_bvh
from .motion import Motion
from .skeleton import figure_height, find_joint, skeleton_family, to_y_up, up_axis

__all__ = [
    "BvhError", "Motion", "POSITION_MODES", "figure_height", "find_joint", "load_bvh", "save_bvh",
    "skeleton_family", "to_y_up", "up_axis",
]
