"""Reading a capture folder for export, with messages that name the file and say what to do."""

from __future__ import annotations

import json
import os
from pathlib import Path


class ExportError(ValueError):
    """An export that cannot be made (bad capture folder, unknown format); the message says why."""


def load_capture(folder: str | os.PathLike):
    """``holocap.fit.capture.Capture.load`` with export-friendly errors.

    A missing folder or file, a corrupt file and a file of another schema version each give an
    ``ExportError`` naming the file; for a version mismatch it says how to get a readable file.
    """
    from holocap.camera import CameraFileError
    from holocap.fit.capture import FILE_VERSION, Capture, CaptureFileError

    folder = Path(folder)
    if not folder.is_dir():
        raise ExportError(f"{folder}: no such capture folder (write one with `holocap capture -o {folder}`)")
    for name in ("capture.npz", "cameras.json"):
        if not (folder / name).is_file():
            raise ExportError(f"{folder / name}: file does not exist; a capture folder holds capture.npz, "
                              f"cameras.json and summary.json (written by `holocap capture -o {folder}`)")
    try:
        return Capture.load(folder)
    except CaptureFileError as error:
        message = str(error)
        if "field 'version'" in message:
            message += (f". This holocap exports capture files of version {FILE_VERSION}: re-run "
                        f"`holocap capture ... -o {folder}` with this holocap to re-create it, or export with "
                        f"the holocap version that wrote it")
        raise ExportError(message) from error
    except CameraFileError as error:
        raise ExportError(str(error)) from error
    except json.JSONDecodeError as error:
        raise ExportError(f"{folder / 'summary.json'}: not valid JSON ({error})") from error
    except (OSError, ValueError, KeyError) as error:
        raise ExportError(f"{folder}: cannot read the capture ({error})") from error
