"""Blender (``bpy`` as a module, Cycles on the CPU) scene building and rendering.

Axes: holocap's world is y up, Blender's is z up. Everything is placed in Blender at
``B = BLENDER_FROM_WORLD @ X`` (+90° about x: ``(x, y, z) -> (x, -z, y)``), i.e. the mesh
vertices from ``HumanModel`` are converted once per frame and written into the mesh; cameras
are converted with the same matrix. A Blender camera looks along its -z axis with y up, an
OpenCV camera along +z with y down, so the camera-to-world rotation in Blender is
``BLENDER_FROM_WORLD @ R.T @ diag(1, -1, -1)``.

Intrinsics: square pixels, the sensor fitted to the long image side (``sensor_fit``
HORIZONTAL/VERTICAL), ``lens = f_px * sensor / max(w, h)``. Blender's image centre is the
middle of the pixel grid, which in OpenCV's pixel-centre convention is ``((w-1)/2, (h-1)/2)``;
a principal point elsewhere becomes ``shift_x = ((w-1)/2 - cx) / max(w, h)``,
``shift_y = (cy - (h-1)/2) / max(w, h)``.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BLENDER_FROM_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
OPENCV_FROM_BLENDER_CAMERA = np.diag([1.0, -1.0, -1.0])
NUM_SEG_AOVS = 6  # colour AOVs x 3 channels = 18 one-hot part channels (holocap uses 16 parts)


def _import_bpy():
    try:
        import bpy  # noqa: F401
    except ImportError as exc:  # pragma: no cover - bpy is a pinned dependency
        raise RuntimeError("holocap.synth needs Blender as a Python module: pip install bpy==5.0.1") from exc
    return bpy


def _oiio():
    bpy = _import_bpy()
    try:
        import OpenImageIO  # noqa: F401
    except ImportError:
        root = Path(bpy.__file__).resolve().parents[3] / "python" / "lib"
        for candidate in root.glob("python3*/site-packages"):
            if str(candidate) not in sys.path:
                sys.path.append(str(candidate))
    import OpenImageIO

    return OpenImageIO


def camera_matrix_world(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Blender camera ``matrix_world`` (4x4, Blender z-up world) from OpenCV ``R``, ``t`` (y-up world)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    centre = -R.T @ t
    matrix = np.eye(4)
    matrix[:3, :3] = BLENDER_FROM_WORLD @ R.T @ OPENCV_FROM_BLENDER_CAMERA
    matrix[:3, 3] = BLENDER_FROM_WORLD @ centre
    return matrix


def camera_intrinsics_to_blender(K: np.ndarray, width: int, height: int) -> dict:
    """Blender camera data settings reproducing ``K`` exactly (square pixels, zero skew)."""
    K = np.asarray(K, dtype=np.float64)
    if abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0] or abs(K[0, 1]) > 1e-9:
        raise ValueError("the Blender renderer needs square pixels (fx == fy) and zero skew")
    long_side = max(width, height)
    sensor = 36.0
    return {
        "sensor_fit": "HORIZONTAL" if width >= height else "VERTICAL",
        "sensor_width": sensor, "sensor_height": sensor,
        "lens": float(K[0, 0]) * sensor / long_side,
        "shift_x": ((width - 1) / 2.0 - float(K[0, 2])) / long_side,
        "shift_y": (float(K[1, 2]) - (height - 1) / 2.0) / long_side,
    }


@dataclass
class RenderedView:
    """One rendered view: ``rgb`` (H, W, 3) uint8 sRGB, ``person_alpha`` (H, W) float32 coverage of the
    subject, ``depth`` (H, W) float32 camera-frame z in metres (inf where nothing), ``part_scores``
    (H, W, P) float32 per-part coverage."""

    rgb: np.ndarray
    person_alpha: np.ndarray
    depth: np.ndarray
    part_scores: np.ndarray


def _srgb(linear: np.ndarray) -> np.ndarray:
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)


class BlenderScene:
    """A Cycles scene for one synthetic scene spec (see ``holocap.synth.scene``).

    Only one exists per process (bpy has one global state): constructing it resets Blender.
    """

    def __init__(self, faces: np.ndarray, num_vertices: int, appearance: dict, environment: dict,
                 samples: int, denoise: bool = True, threads: int = 0, distractor_appearance: dict | None = None):
        self.bpy = bpy = _import_bpy()
        with _quiet():
            bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = self.scene = bpy.context.scene
        scene.render.engine = "CYCLES"
        cycles = scene.cycles
        cycles.device = "CPU"
        cycles.samples = int(samples)
        cycles.use_adaptive_sampling = False
        cycles.use_denoising = bool(denoise)
        if denoise:
            try:
                cycles.denoiser = "OPENIMAGEDENOISE"
            except TypeError:
                pass
            cycles.denoising_prefilter = "FAST"  # the accurate prefilter costs more than the path tracing
            cycles.denoising_quality = "BALANCED"
        cycles.max_bounces = 3
        cycles.diffuse_bounces = 1
        cycles.glossy_bounces = 1
        cycles.transmission_bounces = 1
        cycles.transparent_max_bounces = 2
        cycles.volume_bounces = 0
        cycles.caustics_reflective = False
        cycles.caustics_refractive = False
        cycles.seed = int(environment.get("render_seed", 0))
        scene.render.threads_mode = "FIXED" if threads else "AUTO"
        if threads:
            scene.render.threads = int(threads)
        scene.render.resolution_percentage = 100
        scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
        scene.render.film_transparent = False
        scene.render.use_persistent_data = True
        settings = scene.render.image_settings
        if hasattr(settings, "media_type"):  # Blender >= 5.0 groups formats by media type
            settings.media_type = "MULTI_LAYER_IMAGE"
        settings.file_format = "OPEN_EXR_MULTILAYER"
        settings.color_depth = "32"
        settings.exr_codec = "NONE"
        layer = scene.view_layers[0]
        layer.use_pass_z = True
        layer.use_pass_combined = True
        for name in ["person", *[f"seg{k}" for k in range(NUM_SEG_AOVS)]]:
            aov = layer.aovs.add()
            aov.name = name
            aov.type = "VALUE" if name == "person" else "COLOR"
        self.exposure_key = float(environment.get("exposure_key", 0.85))
        self._build_world(environment)
        self.person = self._build_person("person", faces, num_vertices, appearance, aov=True)
        self.distractor = None
        if distractor_appearance is not None:
            self.distractor = self._build_person("distractor", faces, num_vertices, distractor_appearance, aov=False)
        self._build_environment(environment)
        self.camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
        scene.collection.objects.link(self.camera)
        scene.camera = self.camera
        self._tmpdir = tempfile.mkdtemp(prefix="holocap_synth_")
        weakref.finalize(self, shutil.rmtree, self._tmpdir, True)

    # ------------------------------------------------------------------ materials
    def _material(self, name: str, aov: bool, part_attribute: bool = True):
        bpy = self.bpy
        material = bpy.data.materials.new(name)
        material.use_nodes = True
        nodes, links = material.node_tree.nodes, material.node_tree.links
        bsdf = nodes["Principled BSDF"]
        if aov:
            person = nodes.new("ShaderNodeOutputAOV")
            person.aov_name = "person"
            person.inputs["Value"].default_value = 1.0
            for k in range(NUM_SEG_AOVS):
                attribute = nodes.new("ShaderNodeAttribute")
                attribute.attribute_name = f"seg{k}"
                out = nodes.new("ShaderNodeOutputAOV")
                out.aov_name = f"seg{k}"
                links.new(attribute.outputs["Color"], out.inputs["Color"])
        return material, nodes, links, bsdf

    def _skin_material(self, name: str, look: dict, aov: bool):
        material, nodes, links, bsdf = self._material(name, aov)
        tone = np.asarray(look["skin_rgb"], dtype=float)
        noise = nodes.new("ShaderNodeTexNoise")
        noise.inputs["Scale"].default_value = 40.0
        ramp = nodes.new("ShaderNodeMixRGB") if hasattr(self.bpy.types, "ShaderNodeMixRGB") else None
        if ramp is not None:
            ramp.blend_type = "MIX"
            ramp.inputs["Fac"].default_value = 0.12
            ramp.inputs["Color1"].default_value = (*tone, 1.0)
            ramp.inputs["Color2"].default_value = (*(tone * 0.8), 1.0)
            links.new(noise.outputs["Fac"], ramp.inputs["Fac"])
            links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
        else:
            bsdf.inputs["Base Color"].default_value = (*tone, 1.0)
        bsdf.inputs["Roughness"].default_value = float(look.get("skin_roughness", 0.5))
        bsdf.subsurface_method = "BURLEY"  # cheaper than random walk, fine at these sizes
        bsdf.inputs["Subsurface Weight"].default_value = float(look.get("subsurface", 0.3))
        bsdf.inputs["Subsurface Radius"].default_value = (1.0, 0.35, 0.2)
        bsdf.inputs["Subsurface Scale"].default_value = 0.01
        return material

    def _pattern_material(self, name: str, spec: dict, aov: bool):
        """Two colours mixed by a procedural pattern (noise, checker, wave, brick or plain)."""
        material, nodes, links, bsdf = self._material(name, aov)
        pattern = spec.get("pattern", "plain")
        colour_a, colour_b = spec["colour_a"], spec["colour_b"]
        bsdf.inputs["Roughness"].default_value = float(spec.get("roughness", 0.7))
        if pattern == "plain":
            bsdf.inputs["Base Color"].default_value = (*colour_a, 1.0)
            return material
        coordinates = nodes.new("ShaderNodeTexCoord")
        kind = {"noise": "ShaderNodeTexNoise", "checker": "ShaderNodeTexChecker", "wave": "ShaderNodeTexWave",
                "brick": "ShaderNodeTexBrick"}[pattern]
        texture = nodes.new(kind)
        links.new(coordinates.outputs["Object"], texture.inputs["Vector"])
        texture.inputs["Scale"].default_value = float(spec.get("scale", 5.0))
        mix = nodes.new("ShaderNodeMixRGB")
        mix.inputs["Color1"].default_value = (*colour_a, 1.0)
        mix.inputs["Color2"].default_value = (*colour_b, 1.0)
        links.new(texture.outputs["Fac"], mix.inputs["Fac"])
        links.new(mix.outputs["Color"], bsdf.inputs["Base Color"])
        return material

    def _eye_material(self, name: str, look: dict, aov: bool):
        """Sclera, iris and pupil from the ``eye_dir`` vertex attribute (cosine to the gaze axis)."""
        material, nodes, links, bsdf = self._material(name, aov)
        attribute = nodes.new("ShaderNodeAttribute")
        attribute.attribute_name = "eye_dir"
        ramp = nodes.new("ShaderNodeValToRGB")
        elements = ramp.color_ramp.elements
        ramp.color_ramp.interpolation = "CONSTANT"
        elements[0].position = 0.0
        elements[0].color = (0.85, 0.82, 0.8, 1.0)
        elements[1].position = 0.93
        elements[1].color = (*look["iris_rgb"], 1.0)
        pupil = elements.new(0.985)
        pupil.color = (0.01, 0.01, 0.01, 1.0)
        links.new(attribute.outputs["Fac"], ramp.inputs["Fac"])
        links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
        bsdf.inputs["Roughness"].default_value = 0.05
        bsdf.inputs["Coat Weight"].default_value = 1.0
        return material

    # ------------------------------------------------------------------ objects
    def _build_person(self, name: str, faces: np.ndarray, num_vertices: int, look: dict, aov: bool):
        bpy = self.bpy
        mesh = bpy.data.meshes.new(name)
        mesh.from_pydata(np.zeros((num_vertices, 3)).tolist(), [], faces.tolist())
        mesh.shade_smooth()
        region = np.asarray(look["face_region"], dtype=np.int64)  # material per face
        materials = [self._skin_material(f"{name}_skin", look, aov), self._eye_material(f"{name}_eye", look, aov)]
        for key in ("top", "bottom", "shoes", "hair", "brows", "lips"):
            materials.append(self._pattern_material(f"{name}_{key}", look["materials"][key], aov))
        for material in materials:
            mesh.materials.append(material)
        mesh.polygons.foreach_set("material_index", region.astype(np.int32))
        eye = mesh.attributes.new("eye_dir", "FLOAT", "POINT")
        eye.data.foreach_set("value", np.asarray(look["eye_dir"], dtype=np.float32))
        if aov:
            onehot = np.zeros((len(faces), NUM_SEG_AOVS * 4), dtype=np.float32)
            part = np.asarray(look["face_part"], dtype=np.int64)  # 1..P, 0 = none
            channel = part - 1
            slot, within = channel // 3, channel % 3
            valid = part > 0
            onehot[np.nonzero(valid)[0], slot[valid] * 4 + within[valid]] = 1.0
            for k in range(NUM_SEG_AOVS):
                attribute = mesh.attributes.new(f"seg{k}", "FLOAT_COLOR", "FACE")
                block = onehot[:, k * 4:(k + 1) * 4].copy()
                block[:, 3] = 1.0
                attribute.data.foreach_set("color", block.ravel())
        mesh.update()
        obj = bpy.data.objects.new(name, mesh)
        self.scene.collection.objects.link(obj)
        return obj

    def _build_world(self, env: dict):
        bpy = self.bpy
        world = bpy.data.worlds.new("world")
        self.scene.world = world
        world.use_nodes = True
        nodes, links = world.node_tree.nodes, world.node_tree.links
        background = nodes["Background"]
        sky = nodes.new("ShaderNodeTexSky")
        items = [e.identifier for e in sky.bl_rna.properties["sky_type"].enum_items]
        sky.sky_type = "NISHITA" if "NISHITA" in items else "SINGLE_SCATTERING"
        sun = env["sun"]
        sky.sun_elevation = float(sun["elevation"])
        sky.sun_rotation = float(sun["azimuth"])
        sky.sun_disc = False
        links.new(sky.outputs["Color"], background.inputs["Color"])
        background.inputs["Strength"].default_value = float(env["sky_strength"])

    def _build_environment(self, env: dict):
        bpy = self.bpy
        collection = self.scene.collection
        sun = env["sun"]
        light = bpy.data.lights.new("sun", "SUN")
        light.energy = float(sun["strength"])
        light.color = tuple(sun["colour"])
        light.angle = float(sun.get("angle", 0.05))
        obj = bpy.data.objects.new("sun", light)
        direction = np.array([np.cos(sun["elevation"]) * np.sin(sun["azimuth"]),
                              -np.cos(sun["elevation"]) * np.cos(sun["azimuth"]), np.sin(sun["elevation"])])
        obj.matrix_world = _look_matrix(direction * 10.0, np.zeros(3))
        collection.objects.link(obj)
        for k, area in enumerate(env["area_lights"]):
            light = bpy.data.lights.new(f"area{k}", "AREA")
            light.energy = float(area["power"])
            light.color = tuple(area["colour"])
            light.size = float(area["size"])
            obj = bpy.data.objects.new(f"area{k}", light)
            obj.matrix_world = _look_matrix(BLENDER_FROM_WORLD @ np.asarray(area["position"]),
                                            BLENDER_FROM_WORLD @ np.asarray(area["target"]))
            collection.objects.link(obj)
        for k, plane in enumerate(env["planes"]):
            self._box(f"plane{k}", plane["centre"], plane["size"], plane["yaw"], plane["material"])
        for k, box in enumerate(env["occluders"]):
            self._box(f"occluder{k}", box["centre"], box["size"], box["yaw"], box["material"])

    def _box(self, name, centre, size, yaw, material_spec):
        """An axis-aligned box in holocap's world (size along x, y, z), turned by ``yaw`` about y."""
        bpy = self.bpy
        sx, sy, sz = (np.asarray(size, dtype=float) / 2).tolist()
        corners = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
        c, s = np.cos(yaw), np.sin(yaw)
        rotation = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        world = corners @ rotation.T + np.asarray(centre, dtype=float)
        faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        mesh = bpy.data.meshes.new(name)
        mesh.from_pydata((world @ BLENDER_FROM_WORLD.T).tolist(), [], faces)
        mesh.materials.append(self._pattern_material(f"{name}_mat", material_spec, aov=False))
        mesh.update()
        obj = bpy.data.objects.new(name, mesh)
        self.scene.collection.objects.link(obj)

    # ------------------------------------------------------------------ per frame
    def set_vertices(self, vertices: np.ndarray, distractor: np.ndarray | None = None) -> None:
        """Write the frame's world vertices (V, 3), y up, into the mesh(es)."""
        for obj, verts in ((self.person, vertices), (self.distractor, distractor)):
            if obj is None or verts is None:
                continue
            blender = np.asarray(verts, dtype=np.float64) @ BLENDER_FROM_WORLD.T
            obj.data.vertices.foreach_set("co", blender.astype(np.float32).ravel())
            obj.data.update()

    def render_view(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int, height: int) -> RenderedView:
        bpy = self.bpy
        render = self.scene.render
        render.resolution_x, render.resolution_y = int(width), int(height)
        data = self.camera.data
        for key, value in camera_intrinsics_to_blender(K, width, height).items():
            setattr(data, key, value)
        data.clip_start, data.clip_end = 0.05, 200.0
        from mathutils import Matrix

        self.camera.matrix_world = Matrix(camera_matrix_world(R, t).tolist())
        path = os.path.join(self._tmpdir, "view.exr")
        render.filepath = path
        with _quiet():
            bpy.ops.render.render(write_still=True)
        try:
            return self._read_exr(path, width, height)
        finally:
            Path(path).unlink(missing_ok=True)

    def _read_exr(self, path: str, width: int, height: int) -> RenderedView:
        oiio = _oiio()
        channels: dict[str, np.ndarray] = {}
        image = oiio.ImageInput.open(path)
        if image is None:
            raise RuntimeError(f"could not read Blender's render {path}: {oiio.geterror()}")
        subimage = 0
        while image.seek_subimage(subimage, 0):
            spec = image.spec()
            pixels = image.read_image(subimage, 0, 0, spec.nchannels, "float")
            pixels = np.asarray(pixels).reshape(spec.height, spec.width, spec.nchannels)
            for index, name in enumerate(spec.channelnames):
                channels[name] = pixels[..., index]
            subimage += 1
        image.close()

        def get(suffix: str) -> np.ndarray:
            for name, values in channels.items():
                if name.endswith(suffix):
                    return values
            raise KeyError(f"channel {suffix} not in the render ({sorted(channels)})")

        linear = np.stack([get("Combined.R"), get("Combined.G"), get("Combined.B")], axis=-1)
        # Auto-exposure with subject metering, like a camera: the geometric mean of the subject's 95th
        # and the whole image's 99th luminance percentiles maps to the scene's key.
        luminance = linear @ np.array([0.2126, 0.7152, 0.0722])
        reference = max(float(np.percentile(luminance, 99)), 1e-4)
        alpha = get("person.X") if any(n.endswith("person.X") for n in channels) else None
        if alpha is not None and (alpha > 0.5).sum() >= 50:
            reference = float(np.sqrt(reference * max(float(np.percentile(luminance[alpha > 0.5], 95)), 1e-4)))
        exposure = float(np.clip(self.exposure_key / reference, 0.02, 50.0))
        rgb = (_srgb(linear * exposure) * 255.0 + 0.5).astype(np.uint8)
        depth = get("Depth.Z").astype(np.float32)
        depth = np.where(depth > 1e9, np.inf, depth)
        scores = []
        for k in range(NUM_SEG_AOVS):
            for c in "RGB":
                scores.append(get(f"seg{k}.{c}"))
        return RenderedView(rgb=rgb, person_alpha=get("person.V").astype(np.float32) if any(
            n.endswith("person.V") for n in channels) else get("person.X").astype(np.float32),
            depth=depth, part_scores=np.stack(scores, axis=-1).astype(np.float32))


class _quiet:
    """Silence Blender's per-tile log lines (written to the process's stdout/stderr descriptors)."""

    def __enter__(self):
        if os.environ.get("HOLOCAP_SYNTH_VERBOSE"):
            self.saved = None
            return self
        sys.stdout.flush()
        sys.stderr.flush()
        self.devnull = os.open(os.devnull, os.O_WRONLY)
        self.saved = (os.dup(1), os.dup(2))
        os.dup2(self.devnull, 1)
        os.dup2(self.devnull, 2)
        return self

    def __exit__(self, *exc):
        if self.saved is None:
            return False
        os.dup2(self.saved[0], 1)
        os.dup2(self.saved[1], 2)
        for fd in (*self.saved, self.devnull):
            os.close(fd)
        return False


def _look_matrix(position: np.ndarray, target: np.ndarray) -> "object":
    """A Blender ``matrix_world`` at ``position`` (Blender coords) with -z looking at ``target``."""
    from mathutils import Matrix, Vector

    direction = Vector((np.asarray(target) - np.asarray(position)).tolist())
    rotation = direction.to_track_quat("-Z", "Y").to_matrix().to_4x4()
    rotation.translation = Vector(np.asarray(position).tolist())
    return Matrix(rotation)
