"""The on-disk map, format version 2: what a map is (arrays, manifest), and the rules it must meet.

A map is a directory::

    MAP/manifest.json          format version, counts, units, conventions, cameras, keyframe
                               names, and for every array file its dtype, shape, size and sha256
    MAP/<array>.npy            one plain .npy file per array (loaded with allow_pickle=False,
                               memory-mapped, so a 455k-point map opens in milliseconds)

Arrays (K keyframes, P points, O observations; poses follow :mod:`hierloc.geometry`):

==============================  ===========  ==========================================
keyframe_camera                 int32 K      index into manifest ``cameras``
keyframe_world_from_camera      float64 Kx4x4
points_xyz                      float64 Px3  float64, not float32 + origin: a map in UTM or
                                             ECEF-like coordinates keeps millimetres, and the
                                             cost (24 bytes a point, 11 MB at 455k) is small
points_descriptor               see below    the local descriptor of the point: the medoid of
                                             its observations' (the observed descriptor
                                             closest to all others); SIFT: uint8 Px128,
                                             XFeat: float16 Px64 (unit vectors)
keyframe_obs_indptr             int64 K+1    CSR keyframe -> observations
keyframe_obs_point              int32 O      point observed
keyframe_obs_xy                 float32 Ox2  its keypoint in that keyframe (pixels)
point_obs_indptr                int64 P+1    CSR point -> observations
point_obs_keyframe              int32 O      keyframe observing it
point_obs_xy                    float32 Ox2  the keypoint in that keyframe
------------------------------  -----------  ------------------------------------------
keyframe_global_descriptors     float32 KxD  optional: retrieval descriptors (raw model output)
pca_mean                        float32 D    optional: PCA fitted on the keyframe descriptors
pca_components                  float32 Dxd  optional: projection to d dims (d <= D)
keyframe_global_pca             float32 Kxd  optional: PCA'd, L2-normalised keyframe descriptors
points_freak                    uint8 Px64   optional: binary FREAK descriptor per point
keyframe_obs_descriptor         uint8 Ox128  optional: the descriptor of every observation, in
                                             keyframe_obs order (issue 8: matching against
                                             the place's observations; ~128 bytes each,
                                             memory-mapped: 230 MB at the paper's 1.8M)
points_descriptor_scaled        see below    optional, XFeat: S x P x 64, the point's medoid
                                             descriptor with its keyframes shrunk by each of
                                             ``local_descriptor.scales`` (issue 13)
match_words                     float32 WxF  optional, with points_word: the matching
                                             vocabulary's W words (k-means centres of the
                                             points' descriptors; hierloc.localize.match_index)
points_word                     int32 P      optional: each point's nearest word (0..W-1)
retrieval_graph_onnx            uint8 G      optional: the map's own retrieval network, an ONNX
                                             graph's bytes (issue 32: the student's head trained
                                             on this map's covisibility, ``hierloc-export
                                             train-retrieval``); the keyframe descriptors above
                                             come from it, and the runtime uses it in place of
                                             the shipped student (checked like every array)
keyframe_thumbnail              float32 Kx768  optional, all four or none: each keyframe's
                                             patch-normalised 32x24 thumbnail (issue 32,
                                             hierloc.localize.thumbnail), fused with the
                                             network's similarity (retrieval.thumbnail_weight)
thumbnail_pca_mean              float32 768  its PCA, fitted on the keyframes (as pca_*)
thumbnail_pca_components        float32 768xt
keyframe_thumbnail_pca          float32 Kxt  PCA'd, L2-normalised keyframe thumbnails
==============================  ===========  ==========================================

``manifest.local_descriptor`` says what the local descriptors are (one record for every kind):
``kind`` ``sift``, ``rootsift`` (RootSIFT, Arandjelovic & Zisserman 2012, requantised to uint8 as
:func:`hierloc.features.root_sift` does) or ``xfeat`` (XFeat, :mod:`hierloc.features.xfeat`); ``dim`` and
``dtype`` (uint8 x 128 for SIFT and RootSIFT, float16 x 64 for XFeat: see :data:`LOCAL_DESCRIPTORS`;
they hold for ``points_descriptor`` and ``keyframe_obs_descriptor`` alike), ``selection``
(``medoid``), ``observations`` (whether ``keyframe_obs_descriptor`` is there),
``descriptor_space`` (XFeat: the weights the descriptors come from, ``xfeat:<sha256 prefix>``;
null for SIFT, whose kind says it all), ``settings`` (the profile's ``features`` section the
map was built with, or null) and ``scales`` (the factors of ``points_descriptor_scaled``, S of them
in (0, 1); empty without it: ``build.descriptor_scales``). Every field is there and ``kind`` is
never null (version 2): :class:`LocalDescriptor` is the one source of the record, in memory and
on disk. A version-1 manifest (whose record could be
missing, partial or null: maps saved before issue 8 are SIFT without per-observation descriptors,
maps saved before issue 13 have no ``descriptor_space`` and ``settings``) is read through
:func:`upgrade_v1`, the one place that knows version 1; ``hierloc map upgrade`` re-saves it.
:func:`hierloc.localize.localizer.check_map_descriptors` refuses a profile whose features do not fit the
map (another kind, SIFT vs RootSIFT, other XFeat weights; with ``matching.descriptors:
observations``, a map without per-observation descriptors), naming the profile to use.
float16 for XFeat: the descriptors are unit vectors with components within +-1, where float16
keeps ~3 decimal digits (the L2 distances of the ratio test change by < 1e-3); half the size of
float32, 128 bytes a point.

The package: :mod:`.schema` (this: the format and its rules), :mod:`.store` (the directory:
atomic saves, checked loads), :mod:`.model` (the :class:`~hierloc.map.Map` in memory).

Saving is atomic: everything is written and fsync'ed into a sibling temp directory, which
then replaces the map (the old one is moved aside first and removed last; a crash between
those two renames is recovered by :meth:`Map.load` and by the next save, which also removes
leftovers). Only a hierloc map is ever replaced. Loading checks every file's sha256 and the
manifest's own (``manifest_sha256``), so a corrupted map never localizes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "hierloc-map"
FORMAT_VERSION = 2
#: versions this hierloc reads (older ones through upgrade_v<N>)
READABLE_VERSIONS = (1, 2)
MANIFEST = "manifest.json"
#: Manifest field holding the sha256 of the rest of the manifest (see _manifest_checksum).
MANIFEST_CHECKSUM = "manifest_sha256"
MAX_MANIFEST_BYTES = 256 << 20
MAX_MANIFEST_DEPTH = 32
POSE_CONVENTION = (
    "keyframe_world_from_camera: X_world = R @ X_camera + t (camera x right, y down, z forward); "
    "pixels: COLMAP convention, centre of the top-left pixel at (0.5, 0.5)"
)

LOCAL = "local"  # the dtype of the map's local descriptors (LOCAL_DESCRIPTORS)
# name -> (dtype, shape); shape entries are counts ("K", "P", "O", "K+1", "P+1"), dims ("D", "d"),
# or fixed integers.
REQUIRED_ARRAYS: dict[str, tuple[str, tuple]] = {
    "keyframe_camera": ("int32", ("K",)),
    "keyframe_world_from_camera": ("float64", ("K", 4, 4)),
    "points_xyz": ("float64", ("P", 3)),
    "points_descriptor": (LOCAL, ("P", "F")),  # dtype and dim F: local_descriptor's kind
    "keyframe_obs_indptr": ("int64", ("K+1",)),
    "keyframe_obs_point": ("int32", ("O",)),
    "keyframe_obs_xy": ("float32", ("O", 2)),
    "point_obs_indptr": ("int64", ("P+1",)),
    "point_obs_keyframe": ("int32", ("O",)),
    "point_obs_xy": ("float32", ("O", 2)),
}
OPTIONAL_ARRAYS: dict[str, tuple[str, tuple]] = {
    "keyframe_global_descriptors": ("float32", ("K", "D")),
    "pca_mean": ("float32", ("D",)),
    "pca_components": ("float32", ("D", "d")),
    "keyframe_global_pca": ("float32", ("K", "d")),
    "points_freak": ("uint8", ("P", 64)),
    "keyframe_obs_descriptor": (LOCAL, ("O", "F")),
    "points_descriptor_scaled": (LOCAL, ("S", "P", "F")),
    "match_words": ("float32", ("W", "F")),
    "points_word": ("int32", ("P",)),
    "retrieval_graph_onnx": ("uint8", ("G",)),
    "keyframe_thumbnail": ("float32", ("K", 768)),
    "thumbnail_pca_mean": ("float32", (768,)),
    "thumbnail_pca_components": ("float32", (768, "t")),
    "keyframe_thumbnail_pca": ("float32", ("K", "t")),
}
#: the thumbnail descriptor's arrays (hierloc.localize.thumbnail): all four or none
THUMBNAIL_ARRAYS = ("keyframe_thumbnail", "thumbnail_pca_mean", "thumbnail_pca_components", "keyframe_thumbnail_pca")
ALL_ARRAYS = {**REQUIRED_ARRAYS, **OPTIONAL_ARRAYS}
#: kind -> (dtype stored, dim) of ``points_descriptor`` and ``keyframe_obs_descriptor``
LOCAL_DESCRIPTORS = {"sift": ("uint8", 128), "rootsift": ("uint8", 128), "xfeat": ("float16", 64)}
LOCAL_DESCRIPTOR_KINDS = tuple(LOCAL_DESCRIPTORS)


class MapError(ValueError):
    """A map directory or one of its files is missing, malformed or inconsistent."""


def fail(path: Path, problem: str) -> MapError:
    return MapError(f"{path}: {problem}")


def short(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass(frozen=True)
class LocalDescriptor:
    """What ``points_descriptor`` (and ``keyframe_obs_descriptor``) hold: the one record of it.

    ``kind``: sift, rootsift or xfeat (sets ``dtype`` and ``dim``); ``descriptor_space``: what
    the descriptors come from (XFeat's weights, ``xfeat:<sha256 prefix>``; None for SIFT);
    ``settings``: the profile's ``features`` section the map was built with (or None);
    ``scales``: the factors of ``points_descriptor_scaled`` (each in (0, 1); empty without it)."""

    kind: str = "sift"
    descriptor_space: str | None = None
    settings: dict | None = field(default=None, compare=True, hash=False)
    scales: tuple[float, ...] = ()

    def __post_init__(self):
        if self.kind not in LOCAL_DESCRIPTORS:
            raise MapError(f"unknown local descriptor kind {short(self.kind)}; known: {', '.join(LOCAL_DESCRIPTORS)}")
        scales = tuple(self.scales)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 < v < 1.0 for v in scales):
            raise MapError(f"local_descriptor scales must be numbers in (0, 1), got {short(list(scales))}")
        object.__setattr__(self, "scales", tuple(float(v) for v in scales))
        if self.settings is not None:
            object.__setattr__(self, "settings", dict(self.settings))

    @property
    def dtype(self) -> str:
        return LOCAL_DESCRIPTORS[self.kind][0]

    @property
    def dim(self) -> int:
        return LOCAL_DESCRIPTORS[self.kind][1]

    def record(self, observations: bool) -> dict:
        """The manifest's ``local_descriptor`` (``observations``: the map has per-observation descriptors)."""
        return {
            "kind": self.kind,
            "dim": self.dim,
            "dtype": self.dtype,
            "selection": "medoid",
            "observations": bool(observations),
            "descriptor_space": self.descriptor_space,
            "settings": dict(self.settings) if self.settings is not None else None,
            "scales": list(self.scales),
        }

    @classmethod
    def of(cls, value) -> "LocalDescriptor":
        """A LocalDescriptor, a kind name, or a builder's record dict (``kind`` and any of the fields)."""
        if isinstance(value, cls):
            return value
        if isinstance(value, str):
            return cls(value)
        if isinstance(value, dict):
            return cls(
                value.get("kind") or "sift",
                value.get("descriptor_space"),
                value.get("settings"),
                tuple(value.get("scales") or ()),
            )
        raise MapError(f"a local descriptor is a kind name or a record, not {short(value)}")

    @classmethod
    def from_manifest(cls, record: dict, where: Path) -> "LocalDescriptor":
        """The version-2 record: every field there, ``dim`` and ``dtype`` those of ``kind``."""
        missing = [
            key
            for key in ("kind", "dim", "dtype", "selection", "observations", "descriptor_space", "settings", "scales")
            if key not in record
        ]
        if missing:
            raise fail(where, f"local_descriptor lacks {', '.join(missing)} (a version-2 manifest records every field)")
        if record["kind"] not in LOCAL_DESCRIPTORS:
            raise fail(where, f"local_descriptor kind {short(record['kind'])} is not one of {LOCAL_DESCRIPTOR_KINDS}")
        try:
            result = cls(record["kind"], record["descriptor_space"], record["settings"], tuple(record["scales"]))
        except MapError as error:
            raise fail(where, str(error)) from None
        for key in ("dim", "dtype"):
            if record[key] != getattr(result, key):
                raise fail(
                    where,
                    f"local_descriptor {key} {short(record[key])} is not that of {result.kind} descriptors ({getattr(result, key)!r})",
                )
        return result


def local_descriptor_info(kind: str, descriptor_space: str | None = None, settings: dict | None = None, scales=()) -> LocalDescriptor:
    """The :class:`LocalDescriptor` of a map builder (``metadata["local_descriptor"]`` or ``descriptor=``)."""
    return LocalDescriptor(kind, descriptor_space, settings, tuple(scales))


def upgrade_v1(manifest: dict) -> dict:
    """A version-1 manifest as version 2 (a new dict; the input is not changed).

    The one difference: version 1 could leave the ``local_descriptor`` record out (maps saved
    before issue 8: SIFT, without per-observation descriptors), null its ``kind`` (then the
    features ``metadata.build`` recorded say which, else SIFT, as it was laid out), or miss
    ``descriptor_space``/``settings``/``scales`` (before issue 13). Version 2 records every
    field, with a kind."""
    upgraded = dict(manifest)
    local = manifest.get("local_descriptor")
    local = dict(local) if isinstance(local, dict) else {}
    kind = local.get("kind")
    # no kind: what the build recorded of its features (metadata.build.features), else SIFT
    built = ((manifest.get("metadata") or {}).get("build") or {}).get("features")
    if kind is None and isinstance(built, dict) and ("kind" in built or "root_sift" in built):
        kind = "xfeat" if built.get("kind") == "xfeat" else ("rootsift" if built.get("root_sift") else "sift")
    descriptor = LocalDescriptor(kind or "sift", local.get("descriptor_space"), local.get("settings"), tuple(local.get("scales") or ()))
    observations = "keyframe_obs_descriptor" in (manifest.get("arrays") or {})
    upgraded["local_descriptor"] = {**descriptor.record(observations), **{k: local[k] for k in ("dim", "dtype") if k in local}}
    upgraded["format_version"] = 2
    return upgraded


def manifest_checksum(manifest: dict) -> str:
    """sha256 of the manifest's canonical JSON without this field: cameras, names and counts
    are checked like the arrays (a flipped focal length localizes wrongly too)."""
    content = {k: v for k, v in manifest.items() if k != MANIFEST_CHECKSUM}
    text = json.dumps(content, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def read_manifest(manifest_path: Path) -> dict:
    size = manifest_path.stat().st_size
    if size > MAX_MANIFEST_BYTES:
        raise fail(manifest_path, f"{size} bytes, more than a manifest may be ({MAX_MANIFEST_BYTES})")
    try:
        with open(manifest_path, "rb") as handle:
            manifest = json.loads(handle.read().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise fail(manifest_path, f"not valid JSON ({short(str(error), 200)})") from None
    except RecursionError:
        raise fail(manifest_path, "not a hierloc manifest (JSON nested too deeply)") from None
    if not isinstance(manifest, dict):
        raise fail(manifest_path, f"not a {FORMAT} manifest (a JSON {type(manifest).__name__}, not an object)")
    return manifest


def _depth(value, limit: int) -> int:
    """Nesting depth of a JSON value, without recursion (stops counting past ``limit``)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        deepest = max(deepest, depth)
        if deepest > limit:
            break
        if isinstance(item, dict):
            stack.extend((v, depth + 1) for v in item.values())
        elif isinstance(item, list):
            stack.extend((v, depth + 1) for v in item)
    return deepest


def check_manifest_shape(manifest: dict, where: Path) -> None:
    """The manifest's JSON types, before any of its contents are used."""

    def need(condition: bool, problem: str) -> None:
        if not condition:
            raise fail(where, f"malformed manifest: {problem}")

    def is_int(value) -> bool:
        return isinstance(value, int) and not isinstance(value, bool)

    need(_depth(manifest, MAX_MANIFEST_DEPTH) <= MAX_MANIFEST_DEPTH, f"nested deeper than {MAX_MANIFEST_DEPTH}")
    for key, kind in (("cameras", list), ("keyframes", list), ("arrays", dict), ("counts", dict)):
        need(key in manifest, f"no {key!r}")
        need(isinstance(manifest[key], kind), f"{key!r} must be a JSON {'array' if kind is list else 'object'}")
    need(isinstance(manifest.get("metadata", {}), (dict, type(None))), "'metadata' must be an object")
    need(isinstance(manifest.get("global_descriptor"), (dict, type(None))), "'global_descriptor' must be an object or null")
    local = manifest.get("local_descriptor")
    need(isinstance(local, (dict, type(None))), "'local_descriptor' must be an object or null")
    if isinstance(local, dict):
        for key, kinds, what in (
            ("kind", (str, type(None)), "a string or null"),
            ("dtype", (str,), "a string"),
            ("selection", (str,), "a string"),
            ("observations", (bool,), "true or false"),
            ("descriptor_space", (str, type(None)), "a string or null"),
            ("settings", (dict, type(None)), "an object or null"),
            ("scales", (list,), "an array of numbers"),
        ):
            need(key not in local or isinstance(local[key], kinds), f"local_descriptor.{key} must be {what}")
        need("dim" not in local or is_int(local["dim"]), "local_descriptor.dim must be an integer")
    need(isinstance(manifest.get("units", ""), str), "'units' must be a string")
    if MANIFEST_CHECKSUM in manifest:
        need(isinstance(manifest[MANIFEST_CHECKSUM], str), f"{MANIFEST_CHECKSUM!r} must be a string")
    for i, camera in enumerate(manifest["cameras"]):
        need(isinstance(camera, dict), f"cameras[{i}] must be an object")
        need(isinstance(camera.get("model"), str), f"cameras[{i}].model must be a string")
        need(is_int(camera.get("width")) and is_int(camera.get("height")), f"cameras[{i}] width and height must be integers")
        params = camera.get("params")
        need(
            isinstance(params, list) and all(isinstance(p, (int, float)) and not isinstance(p, bool) for p in params),
            f"cameras[{i}].params must be an array of numbers",
        )
    need(all(isinstance(n, str) for n in manifest["keyframes"]), "keyframe names must be strings")
    for key in ("keyframes", "points", "observations"):
        need(is_int(manifest["counts"].get(key)), f"counts.{key} must be an integer")
    for name, entry in manifest["arrays"].items():
        need(name in ALL_ARRAYS, f"unknown array {short(name)}")
        need(isinstance(entry, dict), f"arrays.{name} must be an object")
        # A plain name inside the map directory, never a path: "../x.npy" or "/etc/x" would
        # read (and reveal the existence and size of) files elsewhere.
        need(entry.get("file") == f"{name}.npy", f"arrays.{name}.file must be {name + '.npy'!r}, got {short(entry.get('file'))}")
        need(is_int(entry.get("bytes")) and entry["bytes"] >= 0, f"arrays.{name}.bytes must be an integer")
        need(
            isinstance(entry.get("shape"), list) and all(is_int(d) and d >= 0 for d in entry["shape"]),
            f"arrays.{name}.shape must be an array of sizes",
        )
        need(isinstance(entry.get("dtype"), str), f"arrays.{name}.dtype must be a string")
        need(isinstance(entry.get("sha256"), str), f"arrays.{name}.sha256 must be a string")


def check_csr(root: Path, prefix: str, indptr: np.ndarray, indices: np.ndarray, num_targets: int) -> None:
    where = root / f"{prefix}_indptr.npy"
    if len(indptr) == 0 or indptr[0] != 0 or indptr[-1] != len(indices):
        raise fail(where, f"CSR pointers must start at 0 and end at {len(indices)}")
    if len(indptr) > 1 and (np.diff(indptr) < 0).any():
        raise fail(where, "CSR pointers decrease")
    if len(indices) and (indices.min() < 0 or indices.max() >= num_targets):
        raise fail(
            root / f"{prefix}_{'point' if prefix == 'keyframe_obs' else 'keyframe'}.npy",
            f"index out of range: values span {int(indices.min())}..{int(indices.max())}, valid 0..{num_targets - 1}",
        )


def _mix64(values: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser, element-wise (uint64, wrapping): a well-spread hash per value."""
    values = values ^ (values >> np.uint64(30))
    values *= np.uint64(0xBF58476D1CE4E5B9)
    values ^= values >> np.uint64(27)
    values *= np.uint64(0x94D049BB133111EB)
    return values ^ (values >> np.uint64(31))


#: observations hashed per step by :func:`_observation_hashes`: its temporaries (~8 arrays of this many
#: 8-byte values, ~32 MB) stay bounded however large the map; a whole-map pass at 10,000 keyframes (2M
#: observations) held ~300 MB at once, the load's peak (issue 29)
HASH_CHUNK = 1 << 19
_MASK64 = (1 << 64) - 1


def _observation_hashes(
    rows: np.ndarray, indptr: np.ndarray, columns: np.ndarray, xy: np.ndarray, row_is_keyframe: bool, num_points: int
) -> tuple[int, int]:
    """Order-free sums over one CSR direction: of hash(keyframe, point) and of hash(keyframe,
    point, keypoint). Equal multisets give equal sums; unequal ones differ but with
    probability 2^-64 (a check for inconsistent writers, not for forgers: those meet sha256).
    Summed over chunks of :data:`HASH_CHUNK` observations (uint64 sums wrap, so the result is
    the whole pass's, bit for bit)."""
    indptr = np.asarray(indptr)
    total_key = total_xy = 0
    for start in range(0, int(indptr[-1]) if len(indptr) else 0, HASH_CHUNK):
        end = min(start + HASH_CHUNK, int(indptr[-1]))
        # the row of each observation start..end-1: the last row whose first observation is at or before it
        row_of = rows[np.searchsorted(indptr, np.arange(start, end), side="right") - 1]
        column = np.asarray(columns[start:end])
        keyframe, point = (row_of, column) if row_is_keyframe else (column, row_of)
        key = _mix64(keyframe.astype(np.uint64) * np.uint64(num_points + 1) + point.astype(np.uint64))
        bits = np.ascontiguousarray(xy[start:end], dtype=np.float32).view(np.uint32).astype(np.uint64)
        with_xy = _mix64(key ^ ((bits[:, 0] << np.uint64(32)) | bits[:, 1]))  # key is mixed already
        total_key = (total_key + int(key.sum(dtype=np.uint64))) & _MASK64
        total_xy = (total_xy + int(with_xy.sum(dtype=np.uint64))) & _MASK64
    return total_key, total_xy


def check_csr_directions_agree(root: Path, arrays: dict) -> None:
    """keyframe -> points and point -> keyframes must list the same observations, with the same
    keypoints: the localizer reads both (clustering one way, matching the other).

    Compared as order-free hash sums, so no sort. At the paper's size (1.8M observations),
    medians of 7 interleaved runs on a loaded 2-core machine: 370 ms, the sha256 of all files
    436 ms. A sort-based comparison (argsort) took 660 ms on a quiet machine, sha256 104 ms."""
    k_indptr, p_indptr = arrays["keyframe_obs_indptr"], arrays["point_obs_indptr"]
    num_keyframes, num_points = len(k_indptr) - 1, len(p_indptr) - 1
    by_keyframe = _observation_hashes(
        np.arange(num_keyframes, dtype=np.int64),
        k_indptr,
        np.asarray(arrays["keyframe_obs_point"]),
        arrays["keyframe_obs_xy"],
        True,
        num_points,
    )
    by_point = _observation_hashes(
        np.arange(num_points, dtype=np.int64), p_indptr, np.asarray(arrays["point_obs_keyframe"]), arrays["point_obs_xy"], False, num_points
    )
    if by_keyframe[0] != by_point[0]:
        raise fail(root / "point_obs_keyframe.npy", "the point -> keyframe observations differ from the keyframe -> point ones")
    if by_keyframe[1] != by_point[1]:
        raise fail(root / "point_obs_xy.npy", "keypoints differ from keyframe_obs_xy for the same observations")


def is_map_dir(path: Path) -> bool:
    try:
        with open(path / MANIFEST, "rb") as handle:
            head = handle.read(4096)
    except OSError:
        return False
    return f'"format": "{FORMAT}"'.encode() in head or f'"format":"{FORMAT}"'.encode() in head
