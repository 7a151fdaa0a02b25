"""Export layer: a capture folder → files other tools open (docs/EXPORT.md).

glTF 2.0 binary (``write_glb``), BVH (``write_bvh``), NumPy/CSV tables (``write_npz``,
``write_csv``), overlay videos (``write_overlay_video``), and an HTML quality report
(``write_report``). The skinned-animation data all exporters share is ``skinned_animation``.
"""

from .animation import SkinnedAnimation, skinned_animation
from .api import FORMATS, export_capture
from .capture_files import ExportError, load_capture

__all__ = ["FORMATS", "ExportError", "export_capture", "SkinnedAnimation", "load_capture", "skinned_animation"]
