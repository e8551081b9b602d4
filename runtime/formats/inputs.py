"""Where input enters hierloc, checked once (issue 23): files, arguments, frames and outputs.

Every reader, verb and output goes through these checks, so that a class of bad input is refused
the same way on every path, with a message naming the file (and line) or the argument and the
problem (a ``ValueError``: the command line ends with one log line and status 2):

* **text files** an operator hands hierloc (query lists, ground truth, calibrations, COLMAP text
  models, trajectories, resumed records): :func:`read_text` caps the size before reading, takes a
  UTF-8 byte-order mark, and refuses binary files and other encodings by name;
* **keys that must be unique** (image ids and names, query names, timestamps):
  :class:`UniqueKeys` refuses the second one, naming both lines: a duplicate is a wrong map or a
  wrong evaluation, never "the second one wins";
* **cameras**: :func:`check_camera` (the ranges themselves are :class:`hierloc.geometry.Camera`'s:
  every Camera made anywhere has positive focal lengths and its principal point inside the image);
* **frames and images** (files, videos, cameras, the Python API): :func:`frame_problem` (depth,
  channels, aspect, ``features.max_image_pixels``) and :func:`query_image`;
* **arguments**: :func:`finite_arguments` makes every float argument of a command line refuse
  ``nan`` and ``inf``; :func:`check_number` the ranges;
* **outputs**: :func:`check_outputs` refuses two outputs (or an output and an input) that are the
  same file (links resolved), an output inside a hierloc map (the next ``map build`` there would
  delete it), a ``--latest`` file that is not a pose record, and a parent folder that is missing
  or not writable; :func:`unix_socket_problem` an AF_UNIX path the kernel cannot take;
* **records** read back (``--resume``): :func:`check_record`, the schema-1 keys and their types.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import numpy as np

#: Largest text input read at all (query lists, ground truth, COLMAP text models, trajectories).
MAX_TEXT_FILE_BYTES = 512 << 20
#: Largest calibration file: a real one is a few hundred bytes.
MAX_CALIBRATION_BYTES = 1 << 20
#: AF_UNIX ``sun_path`` is 108 bytes on Linux, the terminating NUL included.
MAX_UNIX_PATH_BYTES = 107


# --- text files ------------------------------------------------------------------------------------
def quote(value, limit: int = 100) -> str:
    """``repr(value)``, cut to ``limit`` characters: a message quoting a hostile file stays short."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 4] + " ..."


def _check_text_file(path: Path, what: str, max_bytes: int, error) -> None:
    """The checks before reading: exists, a file, not over ``max_bytes``, not binary."""
    try:
        size = os.stat(path).st_size
        if path.is_dir():
            raise error(f"{path}: is a folder, not a {what}")
        if size > max_bytes:
            raise error(f"{path}: {size} bytes, larger than a {what} may be ({max_bytes}); refused before reading")
        with open(path, "rb") as handle:
            head = handle.read(65536)
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except OSError as problem:
        raise error(f"{path}: cannot read the {what} ({problem.strerror or type(problem).__name__})") from None
    if b"\0" in head:
        kind = " (a PNG image)" if head.startswith(b"\x89PNG") else " (a JPEG image)" if head.startswith(b"\xff\xd8") else ""
        raise error(f"{path}: a binary file{kind}, not a {what}")


def read_text(path: str | os.PathLike, what: str, max_bytes: int = MAX_TEXT_FILE_BYTES, error=ValueError) -> str:
    """The UTF-8 text of ``path`` (a byte-order mark dropped); ``error(message)`` naming the file
    when it is missing, a folder, larger than ``max_bytes`` (checked before reading), binary, or
    not UTF-8."""
    path = Path(path)
    _check_text_file(path, what, max_bytes, error)
    try:
        with open(path, "rb") as handle:
            raw = handle.read(max_bytes + 1)  # the file may have grown since the stat
    except OSError as problem:
        raise error(f"{path}: cannot read the {what} ({problem.strerror or type(problem).__name__})") from None
    if len(raw) > max_bytes:
        raise error(f"{path}: larger than a {what} may be ({max_bytes} bytes)")
    if b"\0" in raw:
        raise error(f"{path}: a binary file, not a {what}")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as problem:
        raise error(f"{path}: not UTF-8 text (byte {problem.start}), not a {what}") from None


def numbered_lines(path: str | os.PathLike, what: str, error=ValueError, max_bytes: int = MAX_TEXT_FILE_BYTES):
    """(line number, line without its end) of every line of a capped, non-binary UTF-8 text file,
    read as it goes (a large COLMAP model is not held twice); a byte-order mark is dropped."""
    path = Path(path)
    _check_text_file(path, what, max_bytes, error)
    number = 0
    try:
        with open(path, encoding="utf-8-sig", errors="strict") as handle:
            for number, line in enumerate(handle, start=1):
                if "\0" in line:
                    raise error(f"{path}:{number}: a NUL byte: a binary file, not a {what}")
                yield number, line.rstrip("\r\n")
    except UnicodeDecodeError:
        raise error(f"{path}:{number + 1}: not UTF-8 text, not a {what}") from None
    except OSError as problem:
        raise error(f"{path}: cannot read the {what} ({problem.strerror or type(problem).__name__})") from None


def text_lines(path: str | os.PathLike, what: str, error=ValueError):
    """(line number, stripped text) of the non-empty, non-comment lines of a capped text file."""
    for number, line in numbered_lines(path, what, error):
        line = line.strip()
        if line and not line.startswith("#"):
            yield number, line


class UniqueKeys:
    """Keys that must not repeat in one file: ``add(key, where)`` raises ``error`` naming both places."""

    def __init__(self, what: str, error=ValueError):
        self.what = what
        self.error = error
        self._first: dict = {}

    def add(self, key, where: str) -> None:
        if key in self._first:
            first = self._first[key]
            raise self.error(f"{where}: duplicate {self.what} {quote(key)} (first at {first}); refused: the second must not silently win")
        self._first[key] = where

    def __contains__(self, key) -> bool:
        return key in self._first


def inside_folder(folder: Path, name: str, what: str = "the image folder") -> Path:
    """``folder / name`` for a relative ``name`` that stays inside ``folder`` (no ``..``, not
    absolute, no ``~``, no NUL): image names in query lists, COLMAP models and kapture records."""
    parts = Path(name).parts
    if not name or Path(name).is_absolute() or ".." in parts or name.startswith("~") or "\0" in name:
        raise ValueError(f"image name {quote(name)}: not a relative path inside {what}; refused")
    return Path(folder) / name


# --- cameras -------------------------------------------------------------------------------------
def check_camera(camera, where: str, error=ValueError):
    """The one camera check, for every path a camera comes by (query lists, ``--camera``,
    calibration files, the Python API, map cameras): a :class:`~hierloc.geometry.Camera` (whose
    constructor checks the model, size, finite parameters, focal lengths and principal point)
    whose principal point is inside the image. Returns the camera."""
    from ..geometry import Camera

    if not isinstance(camera, Camera):
        raise error(f"{where}: expected a hierloc.geometry.Camera, got {type(camera).__name__}")
    K = camera.K
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise error(f"{where}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not (0 < K[0, 2] < camera.width and 0 < K[1, 2] < camera.height):
        raise error(f"{where}: principal point ({K[0, 2]}, {K[1, 2]}) outside the {camera.width}x{camera.height} image")
    return camera


# --- frames ----------------------------------------------------------------------------------------
def size_problem(width: int, height: int, max_pixels: int | None) -> str:
    """Why a ``width`` x ``height`` frame is refused before any work ("" when it is not)."""
    if max_pixels and width * height > max_pixels:
        return f"frame is {width}x{height} pixels, more than features.max_image_pixels ({max_pixels})"
    return ""


def frame_problem(image, camera=None, max_pixels: int | None = None) -> str:
    """Why a frame cannot be localized with these intrinsics ("" when it can): every frame of
    every source is checked with this before any work (the service, the capture threads)."""
    from ..features.base import aspect_problem

    if not isinstance(image, np.ndarray) or image.size == 0:
        return "empty frame"
    if image.dtype != np.uint8:
        return f"wrong depth: {image.dtype} (expected 8-bit)"
    if image.ndim == 3 and image.shape[2] not in (1, 3, 4) or image.ndim not in (2, 3):
        return f"wrong channels: shape {image.shape} (expected gray, BGR or BGRA)"
    height, width = image.shape[:2]
    problem = size_problem(width, height, max_pixels)
    if problem:
        return problem
    if camera is not None:
        return aspect_problem(camera, width, height) or ""
    return ""


def query_image(image, max_pixels: int | None = None) -> np.ndarray:
    """A Python API image as 8-bit grayscale, or ``ValueError`` saying why not.

    uint16 is scaled to 8 bits over its full range (``value / 257``: what ``cv2.imread`` does
    with a 16-bit PNG), not clipped at 255; float images in [0, 1] are scaled by 255, others
    clipped to [0, 255]; bool, other integer types and non-finite floats are refused."""
    from ..images import to_grayscale

    if image is None:
        raise ValueError("image is None (no frame: a failed read?)")
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array (or an image file path), got {type(image).__name__}")
    if image.size == 0:
        raise ValueError(f"image is empty (shape {image.shape})")
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise ValueError(f"image must be gray (HxW), BGR or BGRA (HxWx3/4), got shape {image.shape}")
    problem = size_problem(image.shape[1], image.shape[0], max_pixels)
    if problem:
        raise ValueError(problem)
    if image.dtype == np.uint16:
        image = ((image.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    elif image.dtype.kind == "f":
        if not np.isfinite(image).all():
            raise ValueError("image has NaN or infinite values")
    elif image.dtype != np.uint8:
        raise ValueError(f"image depth {image.dtype} is not supported (uint8, uint16 or float)")
    return to_grayscale(image)


# --- arguments -------------------------------------------------------------------------------------
def finite_float(text: str) -> float:
    """argparse type: a float that is finite (``nan`` and ``inf`` are not numbers of anything)."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


finite_float.__name__ = "finite number"  # argparse names the type in its message


def finite_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Make every ``type=float`` argument of ``parser`` and its sub-commands refuse nan and inf."""
    for action in parser._actions:
        if action.type is float:
            action.type = finite_float
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                finite_arguments(sub)
    return parser


def check_number(value, name: str, minimum: float | None = None, maximum: float | None = None, strict: bool = False) -> float:
    """``value`` as a finite float in range (``strict``: above ``minimum``), or ``ValueError`` naming it."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(number):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if minimum is not None and (number <= minimum if strict else number < minimum):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {minimum:g}, got {value!r}")
    if maximum is not None and number > maximum:
        raise ValueError(f"{name} must be <= {maximum:g}, got {value!r}")
    return number


# --- outputs ---------------------------------------------------------------------------------------
def _identity(path: Path) -> tuple:
    """What makes two paths the same file: the device and inode when it exists (hard links),
    else the resolved path (symbolic links, ``..``)."""
    try:
        stat = os.stat(path)
        return ("inode", stat.st_dev, stat.st_ino)
    except OSError:
        return ("path", os.path.realpath(path))


def map_containing(path: Path) -> Path | None:
    """The hierloc map directory ``path`` is in (or is), if any."""
    from ..map.schema import is_map_dir

    resolved = Path(os.path.realpath(path))
    for folder in [resolved, *resolved.parents]:
        if folder.is_dir() and is_map_dir(folder):
            return folder
    return None


def unix_socket_problem(path: str) -> str:
    """Why ``unix:PATH`` cannot be sent to ("" when it can be): the kernel's path length, the folder."""
    size = len(os.fsencode(path))
    if size > MAX_UNIX_PATH_BYTES:
        return f"the socket path is {size} bytes, longer than AF_UNIX allows ({MAX_UNIX_PATH_BYTES}); use a shorter path"
    parent = Path(path).parent
    if not parent.is_dir():
        return f"folder {parent} does not exist (the consumer binds the socket there)"
    return ""


def writable_file_problem(path: Path) -> str:
    """Why a file cannot be written at ``path`` ("" when it can; a missing parent is made)."""
    if path.is_dir():
        return "is a folder"
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent  # the nearest folder that exists: the rest is made
    if not parent.is_dir():
        return f"{parent} is not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"folder {parent} is not writable"
    if path.exists() and not os.access(path, os.W_OK):
        return "is not writable"
    return ""


def is_pose_record_file(path: Path) -> bool:
    """Whether ``path`` is empty or holds one schema-1 record (what ``--latest`` writes)."""
    try:
        if path.stat().st_size == 0:
            return True
        if path.stat().st_size > (1 << 20):
            return False
        record = json.loads(path.read_bytes())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(record, dict) and record.get("schema") == 1 and "frame" in record


def _inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` (resolved) is ``folder`` or lies under it."""
    path, folder = Path(os.path.realpath(path)), Path(os.path.realpath(folder))
    return path == folder or folder in path.parents


def check_outputs(
    outputs: list[tuple[str, Path]],
    inputs: list[tuple[str, Path]] = (),
    replaced: tuple[str, ...] = (),
    open_folders: tuple[str, ...] = (),
) -> None:
    """The one rule of every verb's outputs (issues 23, 28), applied before anything is opened for
    writing: refuse outputs that cannot be written or would destroy something.

    ``outputs``: (what, path) of every file or folder a run writes; ``inputs``: what it reads (files
    or folders: a bag, a map, an image folder). Refused: an output that is the same file as an input
    or as another output (links resolved); an output inside an input folder (a ROS 2 bag, a map, a
    work folder; ``open_folders``: the input folders an output may be put in, e.g. a drop folder's
    ``done/``); an output folder that holds an input (replacing it would delete the input); an
    output inside a hierloc map (the next map save there would delete it). ``replaced``: the
    outputs that are replaced whole (``--latest``): such a file must be ours (a pose record) if it
    exists. Raises ``ValueError`` naming the argument and the problem."""
    seen: dict[tuple, str] = {}
    inputs = [(what, Path(path)) for what, path in inputs if path is not None]
    outputs = [(what, Path(path)) for what, path in outputs if path is not None]
    for what, path in inputs:
        seen.setdefault(_identity(path), what)
    for what, path in outputs:
        identity = _identity(path)
        if identity in seen:
            raise ValueError(f"{what} {path}: the same file as {seen[identity]}; every output needs its own file")
        seen[identity] = what
        inside = map_containing(path if path.exists() else path.parent)
        if inside is not None:
            raise ValueError(f"{what} {path}: inside the hierloc map {inside}; the next map save there would delete it")
        for source, folder in inputs:
            if source in open_folders or not folder.is_dir():
                continue
            if _inside(path, folder):
                raise ValueError(f"{what} {path}: inside {source} {folder}; an output must not be written into an input")
        for source, read in inputs:
            if path.is_dir() and _inside(read, path):
                raise ValueError(f"{what} {path}: holds {source} {read}; writing it would destroy the input")
        if what in replaced and path.exists() and not is_pose_record_file(path):
            raise ValueError(f"{what} {path}: exists and is not a hierloc pose record; refusing to replace it")
    for index, (what, path) in enumerate(outputs):  # a folder output (a map, --work) holding another output
        for other, other_path in outputs[index + 1 :]:
            if _inside(other_path, path) or _inside(path, other_path):
                raise ValueError(f"{other} {other_path} and {what} {path}: one inside the other; every output needs its own place")


def source_path(spec: str | None) -> Path | None:
    """The file or folder a ``--source`` spec reads, where it names one: ``bag:PATH?topic=T``,
    ``pattern:...``, a video file, an image folder (``None`` for cameras and pipelines)."""
    if not spec:
        return None
    if spec.startswith("bag:"):
        return Path(spec[4:].partition("?")[0])
    if spec.startswith(("v4l2:", "gst:", "/dev/")):
        return None
    spec = spec[6:] if spec.startswith("watch:") else spec
    if "%" in spec:
        return Path(spec).parent
    return Path(spec) if os.path.exists(spec) else None


#: what a map verb reads, by argument (the ones a verb does not have are skipped)
MAP_VERB_INPUTS = (
    "--images", "--colmap", "--bag", "--trajectory", "--image-list", "--calibration", "--align", "--extrinsics",
    "--profile", "--sparse", "--database", "--kapture",
)  # fmt: skip


def check_map_verb_outputs(args) -> None:
    """``map build`` / ``import-*``: the map (``--out``) and the work folder (``--work``; ``--sfm``'s
    default ``OUT.sfm``) against every input and each other, before any work (issue 28)."""
    if hasattr(args, "executor"):  # the flags' own ranges come first (--workers 0 is a flag's problem)
        from ..build.executors import check_options

        check_options(args.executor, args.workers, args.ray_address)
    out = Path(args.out)
    work = getattr(args, "work", None)
    if work is None and getattr(args, "sfm", False):
        work = out.parent / f"{out.name}.sfm"
    outputs = [("--out", out)] + ([("--work", Path(work))] if work is not None else [])
    check_outputs(outputs, argument_paths(args, MAP_VERB_INPUTS), open_folders=("--images",))


def argument_paths(args, names: tuple[str, ...]) -> list[tuple[str, Path]]:
    """``[("--name", Path)]`` of the arguments in ``names`` that are given and name a file or folder
    (a profile or device name such as ``default`` is not a path)."""
    found = []
    for name in names:
        value = getattr(args, name.lstrip("-").replace("-", "_"), None)
        if value and not isinstance(value, bool) and os.path.exists(str(value)):
            found.append((name, Path(str(value))))
    return found


# --- records read back -------------------------------------------------------------------------------
def _is_pose(value) -> bool:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return array.shape == (4, 4) and bool(np.isfinite(array).all())


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def record_problem(record, truth: bool = False, required: tuple[str, ...] = ()) -> str:
    """Why a JSON value is not a schema-1 pose record as replay and evaluate write it ("" when it is).
    ``truth``: the run has ground truth, so a localized record has its errors; ``required``: numeric
    keys the reader needs (evaluate's report reads ``inliers``, ``places_found``, ``places_tried``)."""
    if not isinstance(record, dict):
        return f"not a JSON object ({type(record).__name__})"
    name = record.get("name")
    if not isinstance(name, str) or not name:
        return "no name"
    if not isinstance(record.get("success"), bool):
        return "success is not true or false"
    if not isinstance(record.get("frame"), int) or isinstance(record.get("frame"), bool) or record["frame"] < 0:
        return "frame is not an index"
    if not isinstance(record.get("reason"), str):
        return "reason is missing or not text"
    timings = record.get("timings_ms", {})
    if not isinstance(timings, dict) or not all(_is_number(v) for v in timings.values()):
        return "timings_ms is not a mapping of numbers"
    for key in ("inliers", "places_found", "places_tried"):
        if (key in record or key in required) and not _is_number(record.get(key)):
            return f"{key} is {'missing' if key not in record else 'not a number'}"
    if "place_points" in record and not (isinstance(record["place_points"], list) and all(_is_number(v) for v in record["place_points"])):
        return "place_points is not a list of numbers"
    if record["success"]:
        if not _is_pose(record.get("world_from_camera")):
            return "localized, but world_from_camera is not a finite 4x4 pose"
        if truth:
            for key in ("position_error_m", "rotation_error_deg"):
                if not (_is_number(record.get(key)) and record[key] >= 0):
                    return f"localized, but {key} is not a number >= 0"
    if truth and record.get("truth") is not None and not _is_pose(record["truth"]):
        return "truth is not a finite 4x4 pose"
    return ""
