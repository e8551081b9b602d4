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
points_descriptor               uint8 Px128  SIFT, the medoid of the point's observations
                                             (the observed descriptor closest to all others)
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
==============================  ===========  ==========================================

Saving is atomic: everything is written and fsync'ed into a sibling temp directory, which
then replaces the map (the old one is moved aside first and removed last; a crash between
those two renames is recovered by :meth:`Map.load`).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import sha256_file
from .geometry import Camera

FORMAT = "hierloc-map"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
POSE_CONVENTION = (
    "keyframe_world_from_camera: X_world = R @ X_camera + t (camera x right, y down, z forward); "
    "pixels: COLMAP convention, centre of the top-left pixel at (0.5, 0.5)"
)

# name -> (dtype, shape); shape entries are counts ("K", "P", "O", "K+1", "P+1"), dims ("D", "d"),
# or fixed integers.
REQUIRED_ARRAYS: dict[str, tuple[str, tuple]] = {
    "keyframe_camera": ("int32", ("K",)),
    "keyframe_world_from_camera": ("float64", ("K", 4, 4)),
    "points_xyz": ("float64", ("P", 3)),
    "points_descriptor": ("uint8", ("P", 128)),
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
}
ALL_ARRAYS = {**REQUIRED_ARRAYS, **OPTIONAL_ARRAYS}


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
        **optional: np.ndarray,
    ) -> "Map":
        """Build a map from a flat observation list (both CSR directions are derived here)."""
        num_keyframes = len(keyframe_names)
        num_points = len(points_xyz)
        obs_keyframe = np.asarray(obs_keyframe, dtype=np.int64)
        obs_point = np.asarray(obs_point, dtype=np.int64)
        obs_xy = np.asarray(obs_xy, dtype=np.float32).reshape(-1, 2)
        by_keyframe = np.lexsort((obs_point, obs_keyframe))
        by_point = np.lexsort((obs_keyframe, obs_point))
        arrays = {
            "keyframe_camera": np.asarray(keyframe_camera, dtype=np.int32),
            "keyframe_world_from_camera": np.asarray(keyframe_world_from_camera, dtype=np.float64).reshape(-1, 4, 4),
            "points_xyz": np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3),
            "points_descriptor": np.asarray(points_descriptor, dtype=np.uint8).reshape(-1, 128),
            "keyframe_obs_indptr": _indptr(obs_keyframe, num_keyframes),
            "keyframe_obs_point": obs_point[by_keyframe].astype(np.int32),
            "keyframe_obs_xy": obs_xy[by_keyframe],
            "point_obs_indptr": _indptr(obs_point, num_points),
            "point_obs_keyframe": obs_keyframe[by_point].astype(np.int32),
            "point_obs_xy": obs_xy[by_point],
        }
        for name, value in optional.items():
            if value is not None:
                arrays[name] = np.asarray(value, dtype=ALL_ARRAYS[name][0]) if name in ALL_ARRAYS else value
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

    def keyframe_index(self, name: str) -> int:
        index = self.__dict__.setdefault("_name_index", {n: i for i, n in enumerate(self.keyframe_names)})
        if name not in index:
            raise KeyError(f"keyframe {name!r} is not in the map")
        return index[name]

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
            merged[name] = np.ascontiguousarray(value, dtype=ALL_ARRAYS[name][0])
        result = Map(self.keyframe_names, self.cameras, merged, self.units, dict(self.metadata), self.path)
        result.validate(Path("<in memory>"))
        return result

    # --- validation -------------------------------------------------------------------------
    def _dims(self) -> dict[str, int]:
        dims = {"K": self.num_keyframes, "P": self.num_points, "O": self.num_observations}
        dims["K+1"] = dims["K"] + 1
        dims["P+1"] = dims["P"] + 1
        if "pca_components" in self.arrays:
            dims["D"], dims["d"] = (int(v) for v in self.arrays["pca_components"].shape)
        elif "keyframe_global_descriptors" in self.arrays:
            dims["D"] = int(self.arrays["keyframe_global_descriptors"].shape[-1])
        if "d" not in dims and "keyframe_global_pca" in self.arrays:
            dims["d"] = int(self.arrays["keyframe_global_pca"].shape[-1])
        return dims

    def validate(self, root: Path) -> None:
        """Check dtypes, shapes, index ranges, CSR structure and finite values."""
        root = Path(root)
        for name in REQUIRED_ARRAYS:
            if name not in self.arrays:
                raise _fail(root / f"{name}.npy", "required array is missing")
        dims = self._dims()
        for name, array in self.arrays.items():
            if name not in ALL_ARRAYS:
                raise _fail(root / f"{name}.npy", "unknown array name")
            dtype, shape = ALL_ARRAYS[name]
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
            "local_descriptor": {"kind": "sift", "dim": 128, "dtype": "uint8", "selection": "medoid"},
            "global_descriptor": self.metadata.get("global_descriptor"),
            "binary_descriptor": ({"kind": "freak", "bytes": 64} if "points_freak" in self.arrays else None),
            "cameras": [camera.to_dict() for camera in self.cameras],
            "keyframes": self.keyframe_names,
            "metadata": {k: v for k, v in self.metadata.items() if k != "global_descriptor"},
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the map atomically to ``path`` (a directory), replacing any map there."""
        path = Path(path)
        self.validate(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        temp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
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
            with open(temp / MANIFEST, "w") as handle:
                json.dump(manifest, handle, indent=1)
                handle.flush()
                os.fsync(handle.fileno())
            _fsync_dir(temp)
            aside = None
            if path.exists():
                aside = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
                os.rename(path, aside)
            os.rename(temp, path)
            _fsync_dir(path.parent)
            if aside is not None:
                shutil.rmtree(aside, ignore_errors=True)
        except BaseException:
            shutil.rmtree(temp, ignore_errors=True)
            raise
        self.path = path
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, verify: bool = False, mmap: bool = True) -> "Map":
        """Load and validate a map. ``verify=True`` also checks every file's sha256."""
        path = Path(path)
        _recover_interrupted_save(path)
        manifest_path = path / MANIFEST
        if not path.is_dir():
            raise _fail(path, "no map directory here")
        if not manifest_path.is_file():
            raise _fail(manifest_path, "missing: not a hierloc map (no manifest)")
        try:
            with open(manifest_path) as handle:
                manifest = json.load(handle)
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise _fail(manifest_path, f"not valid JSON ({error})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise _fail(manifest_path, f"not a {FORMAT} manifest")
        if manifest.get("format_version") != FORMAT_VERSION:
            raise _fail(
                manifest_path,
                f"format version {manifest.get('format_version')!r}, this hierloc reads version {FORMAT_VERSION}",
            )
        try:
            cameras = [Camera.from_dict(c) for c in manifest["cameras"]]
            names = [str(n) for n in manifest["keyframes"]]
            entries = dict(manifest["arrays"])
            counts = manifest["counts"]
        except (KeyError, TypeError, ValueError) as error:
            raise _fail(manifest_path, f"malformed manifest ({error!r})") from None
        arrays = {}
        for name, entry in entries.items():
            if name not in ALL_ARRAYS:
                raise _fail(manifest_path, f"unknown array {name!r}")
            file = path / str(entry.get("file", f"{name}.npy"))
            if not file.is_file():
                raise _fail(file, "missing")
            size = file.stat().st_size
            if size != entry.get("bytes"):
                raise _fail(file, f"size is {size} bytes, manifest says {entry.get('bytes')} (truncated or replaced)")
            if verify and sha256_file(file) != entry.get("sha256"):
                raise _fail(file, "checksum mismatch (corrupted)")
            try:
                arrays[name] = np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
            except (ValueError, OSError, EOFError) as error:
                raise _fail(file, f"not a readable .npy array ({error})") from None
            if list(arrays[name].shape) != list(entry.get("shape", [])):
                raise _fail(file, f"shape {arrays[name].shape} differs from the manifest's {entry.get('shape')}")
        metadata = dict(manifest.get("metadata") or {})
        if manifest.get("global_descriptor") is not None:
            metadata["global_descriptor"] = manifest["global_descriptor"]
        result = cls(names, cameras, arrays, units=str(manifest.get("units", "unknown")), metadata=metadata, path=path)
        result.validate(path)
        if counts != {"keyframes": result.num_keyframes, "points": result.num_points, "observations": result.num_observations}:
            raise _fail(manifest_path, f"counts {counts} do not match the arrays")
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
            "global_descriptor": self.metadata.get("global_descriptor"),
        }


def verify_map(path: str | os.PathLike) -> Map:
    """Full checks: everything :meth:`Map.load` checks plus every file's sha256."""
    return Map.load(path, verify=True)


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


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _recover_interrupted_save(path: Path) -> None:
    """A crash between moving the old map aside and moving the new one in: restore the old."""
    if path.exists() or not path.parent.is_dir():
        return
    aside = sorted(path.parent.glob(f".{path.name}.old-*"))
    if aside and (aside[-1] / MANIFEST).is_file():
        os.rename(aside[-1], path)
