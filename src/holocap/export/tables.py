"""Plain-table exports: a NumPy archive of everything per frame, and a CSV of the essentials.

``.npz`` (format ``holocap.export`` v1, docs/EXPORT.md): the fitted parameters, posed vertices
and faces, bone heads and frames, the 22 ``body_joints``, expressions, quality per frame.
``.csv``: one row per frame — frame, time, confidence, the 22 body joints (x, y, z, metres, world
y up), root translation and orientation, and the 52 ARKit expression weights — for spreadsheets.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np
import torch

from holocap.model import HumanModel
from holocap.model.body_joints import body_joint_set

from holocap.atomic import write_text_atomic
from holocap.npzfile import write_npz_atomic
from .animation import frame_times

EXPORT_FORMAT = "holocap.export"
EXPORT_VERSION = 1


def _posed(model: HumanModel, capture, vertices: bool):
    joints = body_joint_set()
    params = capture.params.map(lambda value: value.detach().to(model.dtype))
    with torch.no_grad():
        output = model(params, landmark_sets=[joints], vertices=vertices)
    return output, joints


def export_arrays(model: HumanModel, capture, vertices: bool = True) -> dict[str, np.ndarray]:
    """The arrays of the ``.npz`` export (see the module docstring and docs/EXPORT.md)."""
    output, joints = _posed(model, capture, vertices)
    arrays = {f"params/{name}": value.detach().cpu().numpy() for name, value in capture.params.tensors().items()}
    arrays.update({f"labels/{name}": np.array(labels) for name, labels in model.param_labels.items()})
    arrays.update({
        "format": np.array(EXPORT_FORMAT), "version": np.array(EXPORT_VERSION),
        "timestamps": np.asarray(capture.timestamps, dtype=np.float64),
        "times": frame_times(capture.timestamps, capture.params.num_frames),
        "frame_confidence": np.asarray(capture.frame_confidence, dtype=np.float32),
        "reprojection_error_px": np.asarray(capture.reprojection_error_px, dtype=np.float32),
        "camera_names": np.array(capture.cameras.names),
        "bone_labels": np.array(model.bone_labels), "bone_parents": np.array(model.bone_parents, dtype=np.int64),
        "bone_heads": output.joints.numpy().astype(np.float32),
        "bone_transforms": output.joint_transforms.numpy().astype(np.float32),
        "body_joints": output.landmarks[joints.name].numpy().astype(np.float32),
        "body_joint_labels": np.array(joints.labels),
    })
    if vertices:
        arrays["vertices"] = output.vertices.numpy().astype(np.float32)
        arrays["faces"] = np.asarray(model.faces, dtype=np.int32)
    return arrays


def write_npz(model: HumanModel, capture, path: str | os.PathLike, vertices: bool = True) -> Path:
    return write_npz_atomic(path, export_arrays(model, capture, vertices))


def csv_text(model: HumanModel, capture) -> str:
    output, joints = _posed(model, capture, vertices=False)
    points = output.landmarks[joints.name].numpy()
    frames = capture.params.num_frames
    header = ["frame", "time_s", "timestamp_s", "confidence"]
    header += [f"{label}_{axis}" for label in joints.labels for axis in "xyz"]
    header += [f"transl_{axis}" for axis in "xyz"] + [f"global_orient_{axis}" for axis in "xyz"]
    header += list(model.expression_labels)
    times = frame_times(capture.timestamps, frames)
    transl = capture.params.transl.detach().numpy()
    orient = capture.params.global_orient.detach().numpy()
    expression = capture.params.expression.detach().numpy()
    stream = io.StringIO()
    writer = csv.writer(stream, lineterminator="\n")
    writer.writerow(header)
    for f in range(frames):
        row = [f, f"{times[f]:.6f}", f"{float(capture.timestamps[f]):.6f}", f"{float(capture.frame_confidence[f]):.4f}"]
        row += [f"{v:.6f}" for v in points[f].reshape(-1)]
        row += [f"{v:.6f}" for v in transl[f]] + [f"{v:.6f}" for v in orient[f]]
        row += [f"{v:.4f}" for v in expression[f]]
        writer.writerow(row)
    return stream.getvalue()


def write_csv(model: HumanModel, capture, path: str | os.PathLike) -> Path:
    return write_text_atomic(path, csv_text(model, capture))
