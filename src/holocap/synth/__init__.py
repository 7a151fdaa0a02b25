"""Synthetic humans: Blender Cycles renders of the HumanModel with exact ground truth (docs/SYNTH.md)."""

from holocap.synth.dataset import GenerationReport, SceneRenderer, generate, render_scene, scene_seed
from holocap.synth.regions import PART_LABELS, REGION_LABELS, MeshRegions, mesh_regions
from holocap.synth.scene import SceneConfig, SceneSpec, SynthError, sample_scene

__all__ = ["GenerationReport", "SceneRenderer", "generate", "render_scene", "scene_seed", "PART_LABELS",
           "REGION_LABELS", "MeshRegions", "mesh_regions", "SceneConfig", "SceneSpec", "SynthError", "sample_scene"]
