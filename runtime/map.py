"""The on-disk map, format version 1.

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
in (0, 1); empty without it: ``build.descriptor_scales``). Maps saved before issue 8 say ``sift`` (they are) and have no
per-observation descriptors; maps saved before issue 13 have no ``descriptor_space`` and
``settings``; ``kind`` null (an in-memory map made without it) is unchecked and laid out as SIFT.
:func:`hierloc.localizer.check_map_descriptors` refuses a profile whose features do not fit the
map (another kind, SIFT vs RootSIFT, other XFeat weights; with ``matching.descriptors:
observations``, a map without per-observation descriptors), naming the profile to use.
float16 for XFeat: the descriptors are unit vectors with components within +-1, where float16
keeps ~3 decimal digits (the L2 distances of the ratio test change by < 1e-3); half the size of
float32, 128 bytes a point.

Saving is atomic: everything is written and fsync'ed into a sibling temp directory, which
then replaces the map (the old one is moved aside first and removed last; a crash between
those two renames is recovered by :meth:`Map.load` and by the next save, which also removes
leftovers). Only a hierloc map is ever replaced. Loading checks every file's sha256 and the
manifest's own (``manifest_sha256``), so a corrupted map never localizes.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import sha256_file
from .geometry import Camera
from .log import get_logger

logger = get_logger("map")

FORMAT = "hierloc-map"
FORMAT_VERSION = 1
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
}
ALL_ARRAYS = {**REQUIRED_ARRAYS, **OPTIONAL_ARRAYS}
#: kind -> (dtype stored, dim) of ``points_descriptor`` and ``keyframe_obs_descriptor``
LOCAL_DESCRIPTORS = {"sift": ("uint8", 128), "rootsift": ("uint8", 128), "xfeat": ("float16", 64)}
LOCAL_DESCRIPTOR_KINDS = tuple(LOCAL_DESCRIPTORS)


def local_descriptor_info(kind: str, descriptor_space: str | None = None, settings: dict | None = None, scales=()) -> dict:
    """``metadata["local_descriptor"]`` for a map builder: ``kind`` (sift, rootsift, xfeat), what
    the descriptors come from (XFeat's weights), the ``features`` settings built with and the
    ``scales`` of ``points_descriptor_scaled``."""
    if kind not in LOCAL_DESCRIPTORS:
        raise MapError(f"unknown local descriptor kind {kind!r}; known: {', '.join(LOCAL_DESCRIPTORS)}")
    return {
        "kind": kind,
        "descriptor_space": descriptor_space,
        "settings": dict(settings) if settings is not None else None,
        "scales": [float(v) for v in scales],
    }


class MapError(ValueError):
    """A map directory or one of its files is missing, malformed or inconsistent."""


def _fail(path: Path, problem: str) -> MapError:
    return MapError(f"{path}: {problem}")


@dataclass
class Map:
    """A localization map: keyframes with poses, 3D points with descriptors, observations."""

    keyframe_names: list[str]
    cameras: list[Camera]
    arrays: dict[str, np.ndarray]
    units: str = "metres"
    metadata: dict = field(default_factory=dict)
    path: Path | None = None
    # the manifest's local_descriptor as loaded (None: not loaded; builders pass
    # metadata["local_descriptor"]); read it through local_descriptor / local_descriptor_kind
    descriptor_record: dict | None = None
    integrity: str = "not checked (not loaded from disk)"

    # --- construction ---------------------------------------------------------------------
    @classmethod
    def from_observations(
        cls,
        keyframe_names: list[str],
        cameras: list[Camera],
        keyframe_camera: np.ndarray,
        keyframe_world_from_camera: np.ndarray,
        points_xyz: np.ndarray,
        points_descriptor: np.ndarray,
        obs_keyframe: np.ndarray,
        obs_point: np.ndarray,
        obs_xy: np.ndarray,
        units: str = "metres",
        metadata: dict | None = None,
        obs_descriptor: np.ndarray | None = None,
        **optional: np.ndarray,
    ) -> "Map":
        """Build a map from a flat observation list (both CSR directions are derived here).

        ``obs_descriptor`` (O rows like ``points_descriptor``, in the order of the list) becomes
        ``keyframe_obs_descriptor``; ``metadata["local_descriptor"]`` (:func:`local_descriptor_info`)
        says sift, rootsift or xfeat, which sets both arrays' dtype and dim."""
        num_keyframes = len(keyframe_names)
        num_points = len(points_xyz)
        obs_keyframe = np.asarray(obs_keyframe, dtype=np.int64)
        obs_point = np.asarray(obs_point, dtype=np.int64)
        obs_xy = np.asarray(obs_xy, dtype=np.float32).reshape(-1, 2)
        by_keyframe = np.lexsort((obs_point, obs_keyframe))
        by_point = np.lexsort((obs_keyframe, obs_point))
        kind = ((metadata or {}).get("local_descriptor") or {}).get("kind")
        dtype, dim = LOCAL_DESCRIPTORS.get(kind, LOCAL_DESCRIPTORS["sift"]) if isinstance(kind, str) else LOCAL_DESCRIPTORS["sift"]
        arrays = {
            "keyframe_camera": np.asarray(keyframe_camera, dtype=np.int32),
            "keyframe_world_from_camera": np.asarray(keyframe_world_from_camera, dtype=np.float64).reshape(-1, 4, 4),
            "points_xyz": np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3),
            "points_descriptor": np.asarray(points_descriptor, dtype=dtype).reshape(-1, dim),
            "keyframe_obs_indptr": _indptr(obs_keyframe, num_keyframes),
            "keyframe_obs_point": obs_point[by_keyframe].astype(np.int32),
            "keyframe_obs_xy": obs_xy[by_keyframe],
            "point_obs_indptr": _indptr(obs_point, num_points),
            "point_obs_keyframe": obs_keyframe[by_point].astype(np.int32),
            "point_obs_xy": obs_xy[by_point],
        }
        if obs_descriptor is not None:
            arrays["keyframe_obs_descriptor"] = np.ascontiguousarray(np.asarray(obs_descriptor, dtype=dtype).reshape(-1, dim)[by_keyframe])
        for name, value in optional.items():
            if value is not None:
                stored = ALL_ARRAYS[name][0] if name in ALL_ARRAYS else None
                arrays[name] = value if stored is None else np.ascontiguousarray(value, dtype=dtype if stored == LOCAL else stored)
        result = cls(list(keyframe_names), list(cameras), arrays, units=units, metadata=dict(metadata or {}))
        result.validate(Path("<in memory>"))
        return result

    # --- accessors (views on the arrays, no copies) -----------------------------------------
    @property
    def num_keyframes(self) -> int:
        return len(self.keyframe_names)

    @property
    def num_points(self) -> int:
        return int(self.arrays["points_xyz"].shape[0])

    @property
    def num_observations(self) -> int:
        return int(self.arrays["keyframe_obs_point"].shape[0])

    def __getattr__(self, name: str) -> np.ndarray:
        # Arrays read as attributes (map.points_xyz); __getattr__ runs only for missing names.
        arrays = self.__dict__.get("arrays")
        if arrays is not None and name in arrays:
            return arrays[name]
        raise AttributeError(name)

    def has(self, name: str) -> bool:
        return name in self.arrays

    @property
    def local_descriptor(self) -> dict:
        """The ``local_descriptor`` record (see the module docstring): the one loaded from the
        manifest, else the builder's ``metadata["local_descriptor"]``; ``dim`` and ``dtype`` follow
        ``kind`` (unrecorded: SIFT's layout), ``observations`` the arrays."""
        record = self.descriptor_record if self.descriptor_record is not None else self.metadata.get("local_descriptor")
        record = record if isinstance(record, dict) else {}
        kind = record.get("kind")
        dtype, dim = LOCAL_DESCRIPTORS.get(kind, LOCAL_DESCRIPTORS["sift"]) if isinstance(kind, str) else LOCAL_DESCRIPTORS["sift"]
        return {
            "kind": kind,
            "dim": dim,
            "dtype": dtype,
            "selection": "medoid",
            "observations": "keyframe_obs_descriptor" in self.arrays,
            "descriptor_space": record.get("descriptor_space"),
            "settings": record.get("settings"),
            "scales": list(record.get("scales") or []),
        }

    @property
    def local_descriptor_kind(self) -> str | None:
        """``sift``, ``rootsift`` or ``xfeat``: what ``points_descriptor`` (and the observations')
        hold; ``None`` when not recorded."""
        return self.local_descriptor["kind"]

    def keyframe_camera_model(self, keyframe: int) -> Camera:
        return self.cameras[int(self.arrays["keyframe_camera"][keyframe])]

    def keyframe_points(self, keyframe: int) -> np.ndarray:
        start, end = self.arrays["keyframe_obs_indptr"][keyframe : keyframe + 2]
        return self.arrays["keyframe_obs_point"][start:end]

    def point_keyframes(self, point: int) -> np.ndarray:
        start, end = self.arrays["point_obs_indptr"][point : point + 2]
        return self.arrays["point_obs_keyframe"][start:end]

    def track_lengths(self) -> np.ndarray:
        return np.diff(self.arrays["point_obs_indptr"])

    def with_arrays(self, **arrays: np.ndarray) -> "Map":
        """A copy with arrays added or replaced (e.g. retrieval descriptors), validated."""
        merged = dict(self.arrays)
        for name, value in arrays.items():
            if name not in ALL_ARRAYS:
                raise MapError(f"unknown map array {name!r}")
            dtype = ALL_ARRAYS[name][0]
            merged[name] = np.ascontiguousarray(value, dtype=self.local_descriptor["dtype"] if dtype == LOCAL else dtype)
        result = Map(self.keyframe_names, self.cameras, merged, self.units, dict(self.metadata), self.path, self.descriptor_record)
        result.validate(Path("<in memory>"))
        return result

    # --- validation -------------------------------------------------------------------------
    def _dims(self) -> dict[str, int]:
        dims = {"K": self.num_keyframes, "P": self.num_points, "O": self.num_observations, "F": self.local_descriptor["dim"]}
        dims["S"] = len(self.local_descriptor["scales"])
        dims["K+1"] = dims["K"] + 1
        dims["P+1"] = dims["P"] + 1
        if "pca_components" in self.arrays:
            dims["D"], dims["d"] = (int(v) for v in self.arrays["pca_components"].shape)
        elif "keyframe_global_descriptors" in self.arrays:
            dims["D"] = int(self.arrays["keyframe_global_descriptors"].shape[-1])
        if "d" not in dims and "keyframe_global_pca" in self.arrays:
            dims["d"] = int(self.arrays["keyframe_global_pca"].shape[-1])
        return dims

    def _check_local_descriptor(self, root: Path) -> dict:
        """The recorded kind is one hierloc knows, and a recorded dim/dtype is that kind's."""
        record = self.descriptor_record if self.descriptor_record is not None else self.metadata.get("local_descriptor")
        record = record if isinstance(record, dict) else {}
        kind = record.get("kind")
        if kind is not None and kind not in LOCAL_DESCRIPTOR_KINDS:
            raise _fail(root / MANIFEST, f"local_descriptor kind {_short(kind)} is not one of {LOCAL_DESCRIPTOR_KINDS}")
        local = self.local_descriptor
        for key in ("dim", "dtype"):
            if key in record and record[key] != local[key]:
                raise _fail(
                    root / MANIFEST,
                    f"local_descriptor {key} {_short(record[key])} is not that of {kind or 'sift'} descriptors ({local[key]!r})",
                )
        scales = local["scales"]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 < v < 1.0 for v in scales):
            raise _fail(root / MANIFEST, f"local_descriptor scales must be numbers in (0, 1), got {_short(scales)}")
        if bool(scales) != ("points_descriptor_scaled" in self.arrays):
            raise _fail(
                root / "points_descriptor_scaled.npy",
                f"local_descriptor scales {_short(scales)} but the array is {'there' if not scales else 'missing'}",
            )
        return local

    def validate(self, root: Path) -> None:
        """Check dtypes, shapes, index ranges, CSR structure and finite values."""
        root = Path(root)
        for name in REQUIRED_ARRAYS:
            if name not in self.arrays:
                raise _fail(root / f"{name}.npy", "required array is missing")
        local = self._check_local_descriptor(root)
        dims = self._dims()
        for name, array in self.arrays.items():
            if name not in ALL_ARRAYS:
                raise _fail(root / f"{name}.npy", "unknown array name")
            dtype, shape = ALL_ARRAYS[name]
            if dtype == LOCAL:
                dtype = local["dtype"]
            where = root / f"{name}.npy"
            if array.dtype != np.dtype(dtype):
                raise _fail(where, f"dtype is {array.dtype}, expected {dtype}")
            expected = tuple(dims[s] if isinstance(s, str) else s for s in shape)
            if array.shape != expected:
                raise _fail(where, f"shape is {array.shape}, expected {expected}")
            if array.dtype.kind == "f" and array.size and not np.isfinite(array).all():
                bad = int(np.flatnonzero(~np.isfinite(array.reshape(len(array), -1)).all(axis=1))[0])
                raise _fail(where, f"non-finite value (NaN or inf) at row {bad}")
        if len(self.arrays["keyframe_camera"]) and (
            self.arrays["keyframe_camera"].min() < 0 or self.arrays["keyframe_camera"].max() >= len(self.cameras)
        ):
            raise _fail(root / "keyframe_camera.npy", f"camera index outside 0..{len(self.cameras) - 1}")
        _check_csr(root, "keyframe_obs", self.arrays["keyframe_obs_indptr"], self.arrays["keyframe_obs_point"], dims["P"])
        _check_csr(root, "point_obs", self.arrays["point_obs_indptr"], self.arrays["point_obs_keyframe"], dims["K"])
        _check_csr_directions_agree(root, self.arrays)
        if len(set(self.keyframe_names)) != len(self.keyframe_names):
            raise _fail(root / MANIFEST, "keyframe names are not unique")
        rotations = self.arrays["keyframe_world_from_camera"][:, :3, :3]
        if len(rotations):
            orthogonality = np.abs(np.einsum("kij,kil->kjl", rotations, rotations) - np.eye(3)).max()
            if orthogonality > 1e-5:
                raise _fail(root / "keyframe_world_from_camera.npy", "a rotation is not orthonormal")

    # --- persistence ------------------------------------------------------------------------
    def manifest(self) -> dict:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "counts": {
                "keyframes": self.num_keyframes,
                "points": self.num_points,
                "observations": self.num_observations,
            },
            "units": self.units,
            "pose_convention": POSE_CONVENTION,
            "local_descriptor": self.local_descriptor,
            "global_descriptor": self.metadata.get("global_descriptor"),
            "binary_descriptor": ({"kind": "freak", "bytes": 64} if "points_freak" in self.arrays else None),
            "cameras": [camera.to_dict() for camera in self.cameras],
            "keyframes": self.keyframe_names,
            "metadata": {k: v for k, v in self.metadata.items() if k not in ("global_descriptor", "local_descriptor")},
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the map atomically to ``path`` (a directory), replacing the hierloc map there.

        Anything at ``path`` other than a hierloc map (or an empty directory) is refused, never
        deleted. Steps: write and fsync every file into ``.NAME.tmp-<stamp>``; move the old map
        to ``.NAME.old-<stamp>``; move the new one in; fsync the parent; remove the old one.
        ``<stamp>`` is a zero-padded nanosecond time and the pid, bumped past any stamp already
        there, so the newest leftover is the one that sorts last (see :func:`_recover_interrupted_save`).
        """
        path = Path(path)
        self.validate(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        _recover_interrupted_save(path)
        _refuse_to_replace(path)
        _remove_leftovers(path)
        stamp = _next_stamp(path)
        temp = path.parent / f".{path.name}.tmp-{stamp}"
        temp.mkdir()
        try:
            manifest = self.manifest()
            manifest["arrays"] = {}
            for name, array in self.arrays.items():
                file = temp / f"{name}.npy"
                with open(file, "wb") as handle:
                    np.save(handle, np.ascontiguousarray(array), allow_pickle=False)
                    handle.flush()
                    os.fsync(handle.fileno())
                manifest["arrays"][name] = {
                    "file": file.name,
                    "dtype": str(array.dtype),
                    "shape": list(array.shape),
                    "bytes": file.stat().st_size,
                    "sha256": sha256_file(file),
                }
            manifest[MANIFEST_CHECKSUM] = _manifest_checksum(manifest)
            with open(temp / MANIFEST, "w") as handle:
                json.dump(manifest, handle, indent=1)
                handle.flush()
                os.fsync(handle.fileno())
            _fsync_dir(temp)
            aside = None
            if path.exists():
                aside = path.parent / f".{path.name}.old-{stamp}"
                os.rename(path, aside)
            os.rename(temp, path)
            _fsync_dir(path.parent)
        except BaseException:
            shutil.rmtree(temp, ignore_errors=True)
            raise
        if aside is not None:
            shutil.rmtree(aside, ignore_errors=True)  # a crash here leaves a leftover the next save removes
        self.path = path
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, verify: bool = True, mmap: bool = True, strict: bool = False) -> "Map":
        """Load and validate a map, checking every file's sha256 (``verify=False`` skips it).

        The checksums are checked by default because a map with flipped bytes or shifted
        points loads and localizes with confident wrong poses. Cost measured at the paper's map
        size (1,400 keyframes, 455k points, 1.8M observations, 149 MB with FREAK and retrieval
        arrays): sha256 104 ms, crc32 47 ms, reading alone 16 ms (files in the page cache, one
        x86 core with SHA extensions; ARMv8 has them too). sha256 needs no new format field and
        is not forgeable by accident, so it is what the loader checks.

        A manifest saved before manifests carried ``manifest_sha256`` loads with a warning
        (its array files are still checked); ``strict=True`` (``map verify``) refuses it.
        """
        path = Path(path)
        _recover_interrupted_save(path)
        manifest_path = path / MANIFEST
        if not path.is_dir():
            raise _fail(path, "no map directory here")
        if not manifest_path.is_file():
            raise _fail(manifest_path, "missing: not a hierloc map (no manifest)")
        manifest = _read_manifest(manifest_path)
        if manifest.get("format") != FORMAT:
            raise _fail(manifest_path, f"not a {FORMAT} manifest")
        if manifest.get("format_version") != FORMAT_VERSION:
            raise _fail(
                manifest_path,
                f"format version {_short(manifest.get('format_version'))}, this hierloc reads version {FORMAT_VERSION}",
            )
        _check_manifest_shape(manifest, manifest_path)
        integrity = "sha256 checked" if verify else "not checked (verify=False)"
        if verify and MANIFEST_CHECKSUM not in manifest:
            # Saved before manifests carried their own checksum: the array files are still
            # checked; said in the log and in `map info`, refused by `map verify`.
            integrity = f"array files sha256 checked; manifest not checked (no {MANIFEST_CHECKSUM}: re-save the map)"
            if strict:
                raise _fail(manifest_path, f"no {MANIFEST_CHECKSUM} (saved by an older hierloc): re-save the map")
            logger.warning(f"{manifest_path}: {integrity}")
        elif verify and manifest[MANIFEST_CHECKSUM] != _manifest_checksum(manifest):
            raise _fail(manifest_path, "checksum mismatch (the manifest was changed or corrupted)")
        try:
            cameras = [Camera.from_dict(c) for c in manifest["cameras"]]
        except (KeyError, TypeError, ValueError) as error:
            raise _fail(manifest_path, f"bad camera ({_short(str(error), 200)})") from None
        names = list(manifest["keyframes"])
        entries = manifest["arrays"]
        counts = manifest["counts"]
        arrays = {}
        for name, entry in entries.items():
            file = path / entry["file"]
            if not file.is_file():
                raise _fail(file, "missing")
            size = file.stat().st_size
            if size != entry["bytes"]:
                raise _fail(file, f"size is {size} bytes, manifest says {entry['bytes']} (truncated or replaced)")
            if verify and sha256_file(file) != entry["sha256"]:
                raise _fail(file, "checksum mismatch (corrupted)")
            try:
                arrays[name] = np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
            except (ValueError, OSError, EOFError) as error:
                raise _fail(file, f"not a readable .npy array ({_short(str(error), 200)})") from None
            if list(arrays[name].shape) != list(entry["shape"]):
                raise _fail(file, f"shape {arrays[name].shape} differs from the manifest's {_short(entry['shape'])}")
            if str(arrays[name].dtype) != entry["dtype"]:
                raise _fail(file, f"dtype {arrays[name].dtype} differs from the manifest's {_short(entry['dtype'])}")
        metadata = dict(manifest.get("metadata") or {})
        if manifest.get("global_descriptor") is not None:
            metadata["global_descriptor"] = manifest["global_descriptor"]
        record = manifest.get("local_descriptor")
        result = cls(
            names,
            cameras,
            arrays,
            units=str(manifest.get("units", "unknown")),
            metadata=metadata,
            path=path,
            descriptor_record=dict(record) if isinstance(record, dict) else None,
        )
        result.validate(path)
        if counts != {"keyframes": result.num_keyframes, "points": result.num_points, "observations": result.num_observations}:
            raise _fail(manifest_path, f"counts {_short(counts, 200)} do not match the arrays")
        result.integrity = integrity
        return result

    def summary(self) -> dict:
        tracks = self.track_lengths()
        per_keyframe = np.diff(self.arrays["keyframe_obs_indptr"])
        return {
            "path": str(self.path) if self.path else None,
            "keyframes": self.num_keyframes,
            "points": self.num_points,
            "observations": self.num_observations,
            "mean_track_length": float(tracks.mean()) if len(tracks) else 0.0,
            "mean_points_per_keyframe": float(per_keyframe.mean()) if len(per_keyframe) else 0.0,
            "cameras": [c.to_string() for c in self.cameras],
            "units": self.units,
            "optional_arrays": sorted(set(self.arrays) - set(REQUIRED_ARRAYS)),
            "local_descriptor": {k: v for k, v in self.local_descriptor.items() if k != "settings"},
            "global_descriptor": self.metadata.get("global_descriptor"),
            "integrity": self.integrity,
        }


def verify_map(path: str | os.PathLike) -> Map:
    """Full checks: everything :meth:`Map.load` checks, and a manifest without its checksum fails."""
    return Map.load(path, verify=True, strict=True)


def _indptr(rows: np.ndarray, num_rows: int) -> np.ndarray:
    if len(rows) and (rows.min() < 0 or rows.max() >= num_rows):
        raise MapError(f"observation index outside 0..{num_rows - 1}")
    counts = np.bincount(rows, minlength=num_rows) if len(rows) else np.zeros(num_rows, dtype=np.int64)
    indptr = np.zeros(num_rows + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    return indptr


def _check_csr(root: Path, prefix: str, indptr: np.ndarray, indices: np.ndarray, num_targets: int) -> None:
    where = root / f"{prefix}_indptr.npy"
    if len(indptr) == 0 or indptr[0] != 0 or indptr[-1] != len(indices):
        raise _fail(where, f"CSR pointers must start at 0 and end at {len(indices)}")
    if len(indptr) > 1 and (np.diff(indptr) < 0).any():
        raise _fail(where, "CSR pointers decrease")
    if len(indices) and (indices.min() < 0 or indices.max() >= num_targets):
        raise _fail(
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


def _observation_hashes(
    rows: np.ndarray, indptr: np.ndarray, columns: np.ndarray, xy: np.ndarray, row_is_keyframe: bool, num_points: int
) -> tuple[int, int]:
    """Order-free sums over one CSR direction: of hash(keyframe, point) and of hash(keyframe,
    point, keypoint). Equal multisets give equal sums; unequal ones differ but with
    probability 2^-64 (a check for inconsistent writers, not for forgers: those meet sha256)."""
    row_of = np.repeat(rows, np.diff(indptr))
    keyframe, point = (row_of, columns) if row_is_keyframe else (columns, row_of)
    key = _mix64(keyframe.astype(np.uint64) * np.uint64(num_points + 1) + point.astype(np.uint64))
    bits = np.ascontiguousarray(xy, dtype=np.float32).view(np.uint32).astype(np.uint64)
    with_xy = _mix64(key ^ ((bits[:, 0] << np.uint64(32)) | bits[:, 1]))  # key is mixed already
    return int(key.sum(dtype=np.uint64)), int(with_xy.sum(dtype=np.uint64))


def _check_csr_directions_agree(root: Path, arrays: dict) -> None:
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
        raise _fail(root / "point_obs_keyframe.npy", "the point -> keyframe observations differ from the keyframe -> point ones")
    if by_keyframe[1] != by_point[1]:
        raise _fail(root / "point_obs_xy.npy", "keypoints differ from keyframe_obs_xy for the same observations")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _short(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _manifest_checksum(manifest: dict) -> str:
    """sha256 of the manifest's canonical JSON without this field: cameras, names and counts
    are checked like the arrays (a flipped focal length localizes wrongly too)."""
    content = {k: v for k, v in manifest.items() if k != MANIFEST_CHECKSUM}
    text = json.dumps(content, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def _read_manifest(manifest_path: Path) -> dict:
    size = manifest_path.stat().st_size
    if size > MAX_MANIFEST_BYTES:
        raise _fail(manifest_path, f"{size} bytes, more than a manifest may be ({MAX_MANIFEST_BYTES})")
    try:
        with open(manifest_path, "rb") as handle:
            manifest = json.loads(handle.read().decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise _fail(manifest_path, f"not valid JSON ({_short(str(error), 200)})") from None
    except RecursionError:
        raise _fail(manifest_path, "not a hierloc manifest (JSON nested too deeply)") from None
    if not isinstance(manifest, dict):
        raise _fail(manifest_path, f"not a {FORMAT} manifest (a JSON {type(manifest).__name__}, not an object)")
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


def _check_manifest_shape(manifest: dict, where: Path) -> None:
    """The manifest's JSON types, before any of its contents are used."""

    def need(condition: bool, problem: str) -> None:
        if not condition:
            raise _fail(where, f"malformed manifest: {problem}")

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
        need(name in ALL_ARRAYS, f"unknown array {_short(name)}")
        need(isinstance(entry, dict), f"arrays.{name} must be an object")
        # A plain name inside the map directory, never a path: "../x.npy" or "/etc/x" would
        # read (and reveal the existence and size of) files elsewhere.
        need(entry.get("file") == f"{name}.npy", f"arrays.{name}.file must be {name + '.npy'!r}, got {_short(entry.get('file'))}")
        need(is_int(entry.get("bytes")) and entry["bytes"] >= 0, f"arrays.{name}.bytes must be an integer")
        need(
            isinstance(entry.get("shape"), list) and all(is_int(d) and d >= 0 for d in entry["shape"]),
            f"arrays.{name}.shape must be an array of sizes",
        )
        need(isinstance(entry.get("dtype"), str), f"arrays.{name}.dtype must be a string")
        need(isinstance(entry.get("sha256"), str), f"arrays.{name}.sha256 must be a string")


def _is_map_dir(path: Path) -> bool:
    try:
        with open(path / MANIFEST, "rb") as handle:
            head = handle.read(4096)
    except OSError:
        return False
    return f'"format": "{FORMAT}"'.encode() in head or f'"format":"{FORMAT}"'.encode() in head


def check_can_save(path: str | os.PathLike) -> None:
    """Raise :class:`MapError` now if :meth:`Map.save` would refuse ``path`` (before a long build)."""
    _refuse_to_replace(Path(path))


def _refuse_to_replace(path: Path) -> None:
    """Only a hierloc map (or an empty directory) at ``path`` may be replaced."""
    if not os.path.lexists(path):
        return
    if path.is_symlink() or not path.is_dir():
        raise _fail(path, "exists and is not a directory (a file or a symlink); refusing to replace it with a map")
    if _is_map_dir(path):
        from .inputs import foreign_map_entries

        foreign = foreign_map_entries(path)  # a map's directory holding other things: never deleted (issue 23)
        if foreign:
            shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
            raise _fail(path, f"holds files that are not the map's ({shown}); refusing to replace it: move them out first")
        return
    if any(path.iterdir()):
        raise _fail(path, "exists and is not a hierloc map (no manifest.json); refusing to replace it")


def _leftovers(path: Path, kind: str) -> list[Path]:
    """``.NAME.<kind>-<stamp>`` siblings of a map, oldest first (stamps sort by time)."""
    pattern = re.compile(rf"\.{re.escape(path.name)}\.{kind}-(\d{{20}})-(\d+)$")
    found = [p for p in path.parent.iterdir() if pattern.match(p.name)] if path.parent.is_dir() else []
    return sorted(found, key=lambda p: p.name)


def _next_stamp(path: Path) -> str:
    """A time stamp (ns, zero-padded) and the pid, later than any leftover's even if the clock
    went back: so 'newest' is never decided by a random name."""
    now = time.time_ns()
    for kind in ("tmp", "old"):
        for leftover in _leftovers(path, kind):
            now = max(now, int(leftover.name.rsplit("-", 2)[-2]) + 1)
    return f"{now:020d}-{os.getpid()}"


def _remove_leftovers(path: Path) -> None:
    """Temp and old directories of interrupted saves (the map at ``path`` is newer than all)."""
    for kind in ("tmp", "old"):
        for leftover in _leftovers(path, kind):
            pid = int(leftover.name.rsplit("-", 1)[-1])
            if kind == "tmp" and pid != os.getpid() and _alive(pid):
                continue  # another process is saving there right now
            shutil.rmtree(leftover, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def _recover_interrupted_save(path: Path) -> None:
    """A crash between moving the old map aside and moving the new one in: restore the newest
    old map (a temp directory may be incomplete and is never restored)."""
    if os.path.lexists(path) or not path.parent.is_dir():
        return
    for aside in reversed(_leftovers(path, "old")):
        if (aside / MANIFEST).is_file():
            os.rename(aside, path)
            return
