"""FBX export through Blender: the ``.glb`` is imported with ``bpy`` and written by Blender's FBX exporter.

Runs Blender (``bpy``, a pinned dependency) in a child process so its global state never mixes
with the caller's. The scene's frame rate is set to the capture's before import, so each capture
frame is one integer FBX frame (keys baked per frame). Axes: Blender's FBX defaults (Y up,
-Z forward, as FBX tools expect), metres as unit scale 1.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from fractions import Fraction
from pathlib import Path

from holocap.atomic import write_atomic
from .animation import SkinnedAnimation
from .capture_files import ExportError

TIMEOUT_S = 600


def _fps(animation: SkinnedAnimation) -> tuple[int, float]:
    """(fps, fps_base) for Blender: fps / fps_base = the capture's frame rate."""
    import numpy as np

    steps = np.diff(animation.times)
    rate = 1.0 / float(np.median(steps)) if len(steps) else 30.0
    fraction = Fraction(rate).limit_denominator(1001)
    return fraction.numerator, float(fraction.denominator)


def write_fbx(animation: SkinnedAnimation, path: str | os.PathLike) -> Path:
    """Write ``path`` (.fbx) atomically via Blender; returns the path."""
    from .gltf import write_glb

    fps, fps_base = _fps(animation)
    with tempfile.TemporaryDirectory() as scratch:
        glb = write_glb(animation, Path(scratch) / f"{Path(path).stem or 'capture'}.glb")

        def convert(temporary: str) -> None:
            run = subprocess.run([sys.executable, "-m", "holocap.export.fbx", str(glb), temporary, str(fps),
                                  str(fps_base), str(animation.num_frames)],
                                 capture_output=True, text=True, timeout=TIMEOUT_S)
            if run.returncode != 0:
                raise ExportError(f"{path}: Blender's FBX export failed: {run.stderr.strip()[-1500:]}")

        return write_atomic(path, convert)


def _blender_main(glb: str, fbx: str, fps: int, fps_base: float, frames: int) -> None:
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = fps, fps_base
    bpy.ops.import_scene.gltf(filepath=glb)
    for obj in list(scene.objects):  # the importer's bone display shape is not part of the capture
        if obj.type == "MESH" and obj.data.shape_keys is None and obj.parent is None and not obj.vertex_groups:
            bpy.data.objects.remove(obj)
    scene.frame_start, scene.frame_end = 0, frames - 1
    bpy.ops.export_scene.fbx(filepath=fbx, use_selection=False, bake_anim=True, bake_anim_use_all_actions=False,
                             bake_anim_use_nla_strips=False, bake_anim_step=1.0, bake_anim_simplify_factor=0.0,
                             add_leaf_bones=False, object_types={"ARMATURE", "MESH", "EMPTY"})


if __name__ == "__main__":
    _blender_main(sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5]))
