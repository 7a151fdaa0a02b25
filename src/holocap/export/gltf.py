"""glTF 2.0 binary (``.glb``) export: one skinned mesh with 52 ARKit morph targets, animated.

Layout (docs/EXPORT.md): scene root node ``holocap`` (identity) → the bone hierarchy (115 nodes,
``HumanModel.bone_labels``) and the mesh node ``body``, skinned to them. One animation ``capture``
with a translation and a rotation channel per bone and a morph-weights channel on the mesh;
linear interpolation, keys at the capture's timestamps. glTF is y up, metres, like holocap's world,
so no axis change is written. Morph targets carry the ARKit names in ``mesh.extras.targetNames``
(the convention three.js and Blender read).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pygltflib as gl

from holocap.atomic import write_atomic
from .animation import SkinnedAnimation

INFLUENCES_PER_SET = 4


class _Buffer:
    """Accumulates binary data and its accessors (4-byte aligned)."""

    def __init__(self, document: gl.GLTF2) -> None:
        self.document, self.data = document, bytearray()

    def add(self, array: np.ndarray, accessor_type: str, component: int, target: int | None = None,
            min_max: bool = False) -> int:
        array = np.ascontiguousarray(array)
        while len(self.data) % 4:
            self.data.append(0)
        view = gl.BufferView(buffer=0, byteOffset=len(self.data), byteLength=array.nbytes, target=target)
        self.data.extend(array.tobytes())
        self.document.bufferViews.append(view)
        count = array.shape[0]
        accessor = gl.Accessor(bufferView=len(self.document.bufferViews) - 1, componentType=component, count=count,
                               type=accessor_type)
        if min_max:
            flat = array.reshape(count, -1)
            accessor.min, accessor.max = flat.min(axis=0).tolist(), flat.max(axis=0).tolist()
        self.document.accessors.append(accessor)
        return len(self.document.accessors) - 1


def limit_influences(weights: np.ndarray, indices: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Keep each vertex's ``count`` largest skin weights, renormalised (for 4-influence players)."""
    order = np.argsort(-weights, axis=1)[:, :count]
    weights = np.take_along_axis(weights, order, axis=1)
    return weights / weights.sum(axis=1, keepdims=True), np.take_along_axis(indices, order, axis=1)


def glb_document(animation: SkinnedAnimation, name: str = "holocap",
                 max_influences: int | None = None) -> tuple[gl.GLTF2, bytes]:
    """The glTF document and its binary buffer.

    max_influences: None keeps all 9 skin influences per vertex (3 JOINTS/WEIGHTS sets; exact
    playback in Blender); 4 writes one set for players that read only JOINTS_0 (three.js), at up
    to ~1 cm of error near the joints.
    """
    document = gl.GLTF2(asset=gl.Asset(version="2.0", generator="holocap"), scene=0)
    buffer = _Buffer(document)
    f32, u16, u32 = gl.FLOAT, gl.UNSIGNED_SHORT, gl.UNSIGNED_INT
    vertex_target, index_target = gl.ARRAY_BUFFER, gl.ELEMENT_ARRAY_BUFFER

    attributes = gl.Attributes(POSITION=buffer.add(animation.bind_vertices.astype(np.float32), gl.VEC3, f32,
                                                   vertex_target, min_max=True))
    attributes.NORMAL = buffer.add(_vertex_normals(animation.bind_vertices, animation.faces), gl.VEC3, f32,
                                   vertex_target)
    weights, indices = animation.joint_weights, animation.joint_indices
    if max_influences is not None and max_influences < weights.shape[1]:
        weights, indices = limit_influences(weights, indices, max_influences)
    sets = -(-weights.shape[1] // INFLUENCES_PER_SET)
    padded = sets * INFLUENCES_PER_SET
    weights = np.pad(weights, ((0, 0), (0, padded - weights.shape[1]))).astype(np.float32)
    indices = np.pad(indices, ((0, 0), (0, padded - indices.shape[1]))).astype(np.uint16)
    indices[weights == 0] = 0  # unused influences point at the root, as validators prefer
    for s in range(sets):
        columns = slice(s * INFLUENCES_PER_SET, (s + 1) * INFLUENCES_PER_SET)
        setattr(attributes, f"JOINTS_{s}", buffer.add(indices[:, columns], gl.VEC4, u16, vertex_target))
        setattr(attributes, f"WEIGHTS_{s}", buffer.add(weights[:, columns], gl.VEC4, f32, vertex_target))
    targets = [{"POSITION": buffer.add(target.astype(np.float32), gl.VEC3, f32, vertex_target, min_max=True)}
               for target in animation.morph_targets]
    faces = buffer.add(animation.faces.astype(np.uint32).reshape(-1), gl.SCALAR, u32, index_target)
    primitive = gl.Primitive(attributes=attributes, indices=faces, mode=gl.TRIANGLES, targets=targets)
    document.meshes.append(gl.Mesh(name="body", primitives=[primitive], weights=[0.0] * len(targets),
                                   extras={"targetNames": list(animation.expression_labels)}))

    # Nodes: 0 = scene root, 1..J = bones, J+1 = the mesh.
    bones = len(animation.bone_labels)
    first = animation.local_translations[0], animation.local_rotations[0]
    document.nodes.append(gl.Node(name=name, children=[]))
    for joint, label in enumerate(animation.bone_labels):
        document.nodes.append(gl.Node(name=label, translation=first[0][joint].tolist(),
                                      rotation=first[1][joint].tolist(), children=[]))
    for joint, parent in enumerate(animation.bone_parents):
        (document.nodes[0] if parent < 0 else document.nodes[1 + parent]).children.append(1 + joint)
    mesh_node = len(document.nodes)
    document.nodes.append(gl.Node(name="body", mesh=0, skin=0))
    document.nodes[0].children.append(mesh_node)
    roots = [1 + j for j, parent in enumerate(animation.bone_parents) if parent < 0]
    inverse_bind = np.linalg.inv(animation.bind_matrices).transpose(0, 2, 1).astype(np.float32)  # column-major
    document.skins.append(gl.Skin(name="holocap", joints=list(range(1, 1 + bones)), skeleton=roots[0],
                                  inverseBindMatrices=buffer.add(inverse_bind.reshape(bones, 16), gl.MAT4, f32)))
    document.scenes.append(gl.Scene(name=name, nodes=[0]))

    times = buffer.add(animation.times.astype(np.float32), gl.SCALAR, f32, min_max=True)
    samplers, channels = [], []

    def channel(node: int, path: str, values: np.ndarray, accessor_type: str) -> None:
        output = buffer.add(values.astype(np.float32), accessor_type, f32)
        samplers.append(gl.AnimationSampler(input=times, output=output, interpolation="LINEAR"))
        channels.append(gl.AnimationChannel(sampler=len(samplers) - 1, target=gl.AnimationChannelTarget(node=node, path=path)))

    for joint in range(bones):
        channel(1 + joint, "translation", animation.local_translations[:, joint], gl.VEC3)
        channel(1 + joint, "rotation", animation.local_rotations[:, joint], gl.VEC4)
    # Morph weights: one scalar output per target per key, keys in order.
    channel(mesh_node, "weights", animation.morph_weights.reshape(-1), gl.SCALAR)
    document.animations.append(gl.Animation(name="capture", samplers=samplers, channels=channels))

    document.buffers.append(gl.Buffer(byteLength=len(buffer.data)))
    return document, bytes(buffer.data)


def write_glb(animation: SkinnedAnimation, path: str | os.PathLike, max_influences: int | None = None) -> Path:
    """Write ``path`` (.glb) atomically; returns the path. ``max_influences``: see ``glb_document``."""
    path = Path(path)
    document, data = glb_document(animation, name=path.stem or "holocap", max_influences=max_influences)
    document.set_binary_blob(data)
    return write_atomic(path, document.save_binary)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (float32); unused vertices get +y."""
    corners = vertices[faces]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0, normals / np.maximum(length, 1e-30), [0.0, 1.0, 0.0])
    return normals.astype(np.float32)
