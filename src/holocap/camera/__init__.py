"""Camera layer: the pinhole model, pose and alignment tools, and camera files.

A low layer: depends only on torch, numpy, OpenCV, roma, scipy and the standard library.
Conventions and file formats: docs/CAMERAS.md.
"""

from .alignment import average_relative_rotations, average_rotations, relative_rotations, umeyama
from .cameras import DEFAULT_LONG_SIDE_FOV_DEG, Y_UP_FROM_Z_UP, Cameras, default_intrinsics
from .epipolar import EssentialMatrix, essential_matrix, rig_from_tracks
from .files import CameraFileError, load_calibration, load_cameras_json, load_qualisys_calibration, save_cameras_json
from .pnp import MIN_PNP_POINTS, PnPError, PnPResult, solve_pnp
from .projection import Projection, distort, project_points, undistort_pixels
from .self_calibration import RigRefinement, refine_rig
from .triangulation import triangulate_tracks

__all__ = [
    "DEFAULT_LONG_SIDE_FOV_DEG",
    "MIN_PNP_POINTS",
    "Y_UP_FROM_Z_UP",
    "CameraFileError",
    "Cameras",
    "EssentialMatrix",
    "PnPError",
    "PnPResult",
    "Projection",
    "RigRefinement",
    "average_relative_rotations",
    "average_rotations",
    "default_intrinsics",
    "distort",
    "essential_matrix",
    "load_calibration",
    "load_cameras_json",
    "load_qualisys_calibration",
    "project_points",
    "refine_rig",
    "relative_rotations",
    "rig_from_tracks",
    "save_cameras_json",
    "solve_pnp",
    "triangulate_tracks",
    "umeyama",
    "undistort_pixels",
]
