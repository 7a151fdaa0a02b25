"""Which Cycles settings the render time depends on: one scene's frame re-rendered in one process,
one change at a time (docs/BENCHMARKS.md, "Where the time goes").

    .venv/bin/python benchmarks/synthetic/render_settings.py [--seed 0] [--threads 2] \\
        use_denoising=False samples=1 samples=8 use_light_tree=False use_fast_gi=True \\
        diffuse_bounces=0 "w.sampling_method='NONE'" no-subsurface no-aovs no-textures no-sky

Each argument is a change: ``name=value`` sets ``scene.cycles.name`` (``r.name`` the render
settings, ``w.name`` the world's Cycles settings) and is undone after timing; ``no-subsurface``,
``no-aovs``, ``no-textures`` and ``no-sky`` edit the node trees and stay for the later changes. The
baseline is timed first and last; each figure is the best of two renders (512x512, 16 samples,
OpenImageDenoise, as ``speed.py``).
"""

from __future__ import annotations

import argparse
import ast
import time


def strip_nodes(bpy, change: str) -> None:
    """Remove the node kinds a change names from every material (or from the world)."""
    if change == "no-sky":
        tree = bpy.context.scene.world.node_tree
        tree.links.new(tree.nodes["Background"].outputs[0], tree.nodes["World Output"].inputs[0])
        for node in [n for n in tree.nodes if n.bl_idname == "ShaderNodeTexSky"]:
            tree.nodes.remove(node)
        return
    for material in bpy.data.materials:
        if material.node_tree is None:
            continue
        nodes = material.node_tree.nodes
        if change == "no-subsurface" and "Principled BSDF" in nodes:
            nodes["Principled BSDF"].inputs["Subsurface Weight"].default_value = 0.0
        for node in list(nodes):
            if (change == "no-aovs" and node.bl_idname == "ShaderNodeOutputAOV") or (
                    change == "no-textures" and (node.bl_idname.startswith("ShaderNodeTex")
                                                 or node.bl_idname == "ShaderNodeMixRGB")):
                nodes.remove(node)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("changes", nargs="*")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0, help="Cycles threads (0: automatic)")
    args = parser.parse_args()

    import bpy

    from holocap.model import HumanModel
    from holocap.synth.dataset import SceneRenderer
    from holocap.synth.regions import mesh_regions
    from holocap.synth.scene import SceneConfig, sample_scene

    model = HumanModel()
    regions = mesh_regions(model)
    config = SceneConfig(num_views=1, num_frames=1, resolution=512, samples=16, aspect="square", denoise=True)
    spec = sample_scene(model, regions, args.seed, config)
    renderer = SceneRenderer(model, regions, spec, config, threads=args.threads)
    output, _ = renderer.frame_geometry(0)
    renderer.scene.set_vertices(output.vertices[0].double().numpy())
    scene = renderer.scene.scene
    K, R, t = spec.K[0], spec.R[0, 0], spec.t[0, 0]
    width, height = (int(x) for x in spec.image_size[0])

    def timed(label: str) -> None:
        seconds = []
        for _ in range(2):
            start = time.perf_counter()
            renderer.scene.render_view(K, R, t, width, height)
            seconds.append(time.perf_counter() - start)
        print(f"{label:40s} {min(seconds):6.2f} s", flush=True)

    renderer.scene.render_view(K, R, t, width, height)  # kernels, BVH
    timed("baseline")
    owners = {"r": scene.render, "w": scene.world.cycles}
    for change in args.changes:
        if "=" not in change:
            strip_nodes(bpy, change)
            timed(change)
            continue
        name, value = change.split("=", 1)
        owner = owners[name[0]] if name[1:2] == "." else scene.cycles
        name = name[2:] if name[1:2] == "." else name
        saved = getattr(owner, name)
        setattr(owner, name, type(saved)(ast.literal_eval(value)))
        timed(change)
        setattr(owner, name, saved)
    timed("baseline again")


if __name__ == "__main__":
    main()
