"""The browser viewer of a capture: a self-contained folder three.js plays, and a local server.

``write_viewer(CAPTURE, OUT)`` writes (docs/EXPORT.md, "Browser viewer"):

- ``index.html``, ``viewer.js``, ``viewer.css``: the page (package data in ``holocap/export/viewer/``);
- ``three/...``: the three.js modules the page imports, copied from ``node_modules`` (``npm ci``
  in the holocap checkout, or ``HOLOCAP_NODE_MODULES``), found by following their imports;
- ``capture.glb``: the skinned, animated mesh with one JOINTS_0/WEIGHTS_0 set (three.js reads
  no other), from ``write_glb(..., max_influences=4)``;
- ``viewer.json``: frame times, the capture's timestamps, the cameras (K, R, t, image size, time
  offset) and the video of each camera; ``build`` fingerprints what the folder was made from;
- ``videos/<camera>.<ext>``: the capture's input videos (hard links where possible, else copies).

``viewer_is_current`` says whether such a folder still matches its capture and this holocap;
``serve_viewer`` serves one on 127.0.0.1 (with HTTP range requests, which video seeking needs).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path

from .capture_files import ExportError, load_capture

VIEWER_FORMAT, VIEWER_VERSION = "holocap.viewer", 1
ASSETS = ("index.html", "viewer.js", "viewer.css")
GLB_NAME = "capture.glb"
CAPTURE_FILES = ("capture.npz", "cameras.json", "summary.json")
# Import specifiers of the page: 'three' and 'three/addons/...' (the index.html import map).
THREE_ENTRY = "build/three.module.js"
ADDONS = "examples/jsm/"
_IMPORT = re.compile(r"""^[ \t]*(?:import|export)\b[^;'"]*?\bfrom[ \t]*['"]([^'"]+)['"]"""
                     r"""|^[ \t]*import[ \t]*['"]([^'"]+)['"]""", re.MULTILINE)


def find_node_modules() -> Path:
    """The ``node_modules`` folder holding three.js: ``$HOLOCAP_NODE_MODULES``, else the nearest
    ``node_modules`` above this package (the checkout's, made by ``npm ci``).

    Raises ExportError, saying how to install it, when three.js is not there.
    """
    setting = os.environ.get("HOLOCAP_NODE_MODULES")
    if setting:
        candidates = [Path(setting)]
    else:
        candidates = [parent / "node_modules" for parent in Path(__file__).resolve().parents]
    for candidate in candidates:
        if (candidate / "three" / "package.json").is_file():
            return candidate
    where = (f"{candidates[0]} (HOLOCAP_NODE_MODULES) has no three/package.json" if setting
             else "no node_modules/three found above the holocap package")
    raise ExportError(f"the viewer needs three.js from npm: {where}. Run `npm ci` in the holocap checkout "
                      f"(`make test` and `make demo` run it), or set HOLOCAP_NODE_MODULES to a node_modules "
                      f"folder that holds three")


def _asset_text(name: str) -> str:
    asset = resources.files("holocap.export") / "viewer" / name
    try:
        return asset.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ExportError(f"{asset}: the viewer's page is not installed with holocap (package data "
                          f"holocap/export/viewer/ missing from this install; reinstall holocap)") from None


def three_files(node_modules: Path, sources: list[str]) -> list[str]:
    """Paths (relative to ``node_modules/three``) of every three.js module ``sources`` import, transitively."""
    three = node_modules / "three"
    wanted: list[str] = []
    pending = [(spec, None) for text in sources for spec in _imports(text)]
    while pending:
        spec, importer = pending.pop()
        if spec == "three":
            relative = THREE_ENTRY
        elif spec.startswith("three/addons/"):
            relative = ADDONS + spec[len("three/addons/"):]
        elif spec.startswith(("./", "../")) and importer is not None:
            relative = os.path.normpath(os.path.join(os.path.dirname(importer), spec)).replace(os.sep, "/")
        else:
            continue  # not a three.js module (the page imports nothing else)
        if relative in wanted:
            continue
        path = three / relative
        if relative.startswith("..") or not path.is_file():
            raise ExportError(f"{path}: three.js module not found (imported as {spec!r}); "
                              f"reinstall with `npm ci`")
        wanted.append(relative)
        pending += [(inner, relative) for inner in _imports(path.read_text(encoding="utf-8"))]
    return sorted(wanted)


def _imports(text: str) -> list[str]:
    return [a or b for a, b in _IMPORT.findall(text)]


def _digest(paths: list[Path], extra: str = "") -> str:
    digest = hashlib.sha256(extra.encode())
    for path in paths:
        digest.update(path.name.encode())
        if path.is_file():
            with open(path, "rb") as stream:
                for block in iter(lambda: stream.read(1 << 20), b""):
                    digest.update(block)
    return digest.hexdigest()


def build_fingerprint(folder: str | os.PathLike, node_modules: Path | None = None,
                      inputs: list[Path] | None = None) -> dict[str, str]:
    """What a viewer folder is made from: the capture's files, the page's assets and three.js,
    and the videos found (path, size, time). A folder whose ``viewer.json`` holds another is stale."""
    folder = Path(folder)
    node_modules = node_modules or find_node_modules()
    three = json.loads((node_modules / "three" / "package.json").read_text())["version"]
    assets = hashlib.sha256("".join(_asset_text(name) for name in ASSETS).encode()).hexdigest()
    capture = _digest([folder / name for name in CAPTURE_FILES])
    videos = hashlib.sha256(json.dumps(
        {name: [str(path.resolve()), path.stat().st_size, path.stat().st_mtime_ns]
         for name, path in sorted(_videos(folder, inputs).items())}).encode()).hexdigest()
    return {"capture": capture, "assets": assets, "three": three, "videos": videos}


def _videos(folder: Path, inputs: list[Path] | None) -> dict[str, Path]:
    """Camera name → input video file (image folders and images are left out: no <video> plays them)."""
    from holocap.io.images import is_image_path

    from .overlay import _sources

    capture = load_capture(folder)
    return {name: path for name, path in _sources(capture, inputs).items()
            if path.is_file() and not is_image_path(path)}


def viewer_is_current(folder: str | os.PathLike, out: str | os.PathLike, inputs: list[Path] | None = None) -> bool:
    """Whether ``out`` is a viewer of the capture in ``folder`` made from its present files by this holocap."""
    out = Path(out)
    try:
        config = json.loads((out / "viewer.json").read_text())
    except (OSError, ValueError):
        return False
    if config.get("format") != VIEWER_FORMAT or config.get("version") != VIEWER_VERSION:
        return False
    files = [*ASSETS, GLB_NAME, *config.get("three_files", []),
             *(c["video"] for c in config.get("cameras", []) if c.get("video"))]
    if not all((out / name).is_file() for name in files):
        return False
    return config.get("build") == build_fingerprint(folder, inputs=inputs)


def write_viewer(folder: str | os.PathLike, out: str | os.PathLike, model=None,
                 inputs: list[Path] | None = None) -> Path:
    """Write the viewer folder of the capture in ``folder`` to ``out``; returns ``out``.

    ``out`` is replaced as a whole (written beside it, then moved in); an existing ``out`` that is
    not a viewer folder is refused. inputs: the footage (default: summary.json's inputs, matched to
    cameras by file stem); cameras without a video are listed in ``viewer.json``'s ``missing_videos``.
    """
    folder, out = Path(folder), Path(out)
    node_modules = find_node_modules()  # before the slow part: say early what is missing
    capture = load_capture(folder)
    if out.exists() and not (out / "viewer.json").is_file():
        raise ExportError(f"{out}: exists and is not a holocap viewer folder; choose another output with -o")
    assets = {name: _asset_text(name) for name in ASSETS}
    modules = three_files(node_modules, [assets["viewer.js"]])
    videos = _videos(folder, inputs)
    if model is None:
        from holocap.model import HumanModel

        model = HumanModel()
    from .animation import skinned_animation
    from .gltf import write_glb

    animation = skinned_animation(model, capture.params, capture.timestamps)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    try:
        for name, text in assets.items():
            (staging / name).write_text(text, encoding="utf-8")
        for relative in [*modules, "LICENSE"]:
            target = staging / "three" / relative
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(node_modules / "three" / relative, target)
        write_glb(animation, staging / GLB_NAME, max_influences=4)
        cameras, missing = [], []
        cams = capture.cameras
        for c, name in enumerate(cams.names):
            video = None
            if name in videos:
                video = f"videos/{name}{videos[name].suffix.lower()}"
                _link_or_copy(videos[name], staging / video)
            else:
                missing.append(name)
            cameras.append({"name": name, "K": cams.K[c].tolist(), "R": cams.R[c].tolist(), "t": cams.t[c].tolist(),
                            "image_size": [int(v) for v in cams.image_size[c]],
                            "time_offset": float(cams.time_offset[c]), "video": video})
        config = {
            "format": VIEWER_FORMAT, "version": VIEWER_VERSION, "name": folder.resolve().name or "capture",
            "glb": GLB_NAME, "frames": int(capture.params.num_frames),
            "times": [float(t) for t in animation.times],
            "timestamps": [float(t) for t in capture.timestamps],
            "frame_confidence": [round(float(v), 4) for v in capture.frame_confidence],
            "bones": list(animation.bone_labels),
            "cameras": cameras, "missing_videos": missing,
            "three_version": json.loads((node_modules / "three" / "package.json").read_text())["version"],
            "three_files": [f"three/{relative}" for relative in modules],
            "build": build_fingerprint(folder, node_modules, inputs),
        }
        (staging / "viewer.json").write_text(json.dumps(config), encoding="utf-8")
        for path in [staging, *staging.rglob("*")]:
            if path.is_dir():
                os.chmod(path, 0o755)
            elif path.parent.name != "videos":  # videos may be hard links to the inputs: left as they are
                os.chmod(path, 0o644)
        if out.exists():
            shutil.rmtree(out)
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def _link_or_copy(source: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


class ViewerRequestHandler(SimpleHTTPRequestHandler):
    """Static files with single-range requests (browsers seek videos with them), no caching, quiet."""

    extensions_map = {**SimpleHTTPRequestHandler.extensions_map, ".js": "text/javascript", ".mjs": "text/javascript",
                      ".json": "application/json", ".glb": "model/gltf-binary", ".mp4": "video/mp4",
                      ".webm": "video/webm", ".css": "text/css"}
    _remaining: int | None = None

    def end_headers(self) -> None:
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Cache-Control", "no-store")
        super().end_headers()

    def send_head(self):
        self._remaining = None
        header = self.headers.get("Range", "")
        match = re.fullmatch(r"bytes=(\d*)-(\d*)", header.strip())
        path = self.translate_path(self.path)
        if not match or not os.path.isfile(path) or match.group(0) == "bytes=-":
            return super().send_head()
        size = os.path.getsize(path)
        first, last = match.groups()
        if first:
            start, end = int(first), min(int(last), size - 1) if last else size - 1
        else:  # the last N bytes
            start, end = max(0, size - int(last)), size - 1
        if start >= size or start > end:
            self.send_response(416)
            self.send_header("Content-Range", f"bytes */{size}")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return None
        stream = open(path, "rb")
        stream.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", self.guess_type(path))
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.end_headers()
        self._remaining = end - start + 1
        return stream

    def copyfile(self, source, outputfile) -> None:
        if self._remaining is None:
            return super().copyfile(source, outputfile)
        remaining = self._remaining
        while remaining > 0:
            block = source.read(min(1 << 16, remaining))
            if not block:
                break
            outputfile.write(block)
            remaining -= len(block)

    def log_message(self, format, *args) -> None:
        if getattr(self.server, "verbose", False):
            super().log_message(format, *args)


class ViewerServer(ThreadingHTTPServer):
    daemon_threads = True
    verbose = False

    def handle_error(self, request, client_address) -> None:
        import sys

        if isinstance(sys.exc_info()[1], ConnectionError):
            return  # the browser dropped a video request it no longer needs
        super().handle_error(request, client_address)


def serve_viewer(out: str | os.PathLike, port: int = 8765, verbose: bool = False) -> ViewerServer:
    """A server (not yet serving: call ``serve_forever``) of the folder ``out`` on 127.0.0.1 only.

    port 0 picks a free port; ``server.server_address[1]`` is the one bound.
    """
    server = ViewerServer(("127.0.0.1", port), partial(ViewerRequestHandler, directory=str(out)))
    server.verbose = verbose
    return server


def prepare_viewer(folder: str | os.PathLike, out: str | os.PathLike | None = None, rebuild: bool = False,
                   model=None, progress=None) -> tuple[Path, bool]:
    """The viewer folder of a capture (default ``CAPTURE/export/viewer``), built when missing or stale.

    Returns the folder and whether it was (re)built; ``progress()`` is called before a build.
    Raises ExportError for a missing or corrupt capture folder or a missing three.js.
    """
    from .api import default_output

    folder = Path(folder)
    load_capture(folder)  # refuse a bad capture folder before anything else
    out = Path(out) if out is not None else default_output(folder, "viewer")
    find_node_modules()
    if not rebuild and viewer_is_current(folder, out):
        return out, False
    if progress is not None:
        progress()
    return write_viewer(folder, out, model=model), True
