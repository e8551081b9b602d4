"""The map in memory: keyframes with poses, 3D points with descriptors, observations (both CSR
directions), views on memory-mapped arrays. Its format and rules are :mod:`.schema`, its files
:mod:`.store`."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry import Camera
from .schema import (
    ALL_ARRAYS,
    FORMAT,
    FORMAT_VERSION,
    LOCAL,
    MANIFEST,
    POSE_CONVENTION,
    REQUIRED_ARRAYS,
    THUMBNAIL_ARRAYS,
    LocalDescriptor,
    MapError,
    check_csr,
    check_csr_directions_agree,
    fail,
    short,
)
from .store import read_map_dir, write_map_dir


@dataclass
class Map:
    """A localization map: keyframes with poses, 3D points with descriptors, observations."""

    keyframe_names: list[str]
    cameras: list[Camera]
    arrays: dict[str, np.ndarray]
    units: str = "metres"
    metadata: dict = field(default_factory=dict)
    path: Path | None = None
    # What points_descriptor holds: the one record of it (schema.LocalDescriptor). A builder may
    # pass it as metadata["local_descriptor"] instead (moved here); a map made without saying is
    # SIFT's layout, as every version-1 map without a record was (schema.upgrade_v1).
    descriptor: LocalDescriptor | None = None
    integrity: str = "not checked (not loaded from disk)"

    def __post_init__(self):
        given = self.metadata.pop("local_descriptor", None) if isinstance(self.metadata, dict) else None
        if self.descriptor is None:
            self.descriptor = LocalDescriptor.of(given) if given is not None else LocalDescriptor("sift")
        else:
            self.descriptor = LocalDescriptor.of(self.descriptor)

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
        descriptor: LocalDescriptor | str | None = None,
        **optional: np.ndarray,
    ) -> "Map":
        """Build a map from a flat observation list (both CSR directions are derived here).

        ``obs_descriptor`` (O rows like ``points_descriptor``, in the order of the list) becomes
        ``keyframe_obs_descriptor``; ``descriptor`` (a :class:`LocalDescriptor`, a kind, or
        ``metadata["local_descriptor"]``; default SIFT) sets both arrays' dtype and dim."""
        num_keyframes = len(keyframe_names)
        num_points = len(points_xyz)
        obs_keyframe = np.asarray(obs_keyframe, dtype=np.int64)
        obs_point = np.asarray(obs_point, dtype=np.int64)
        obs_xy = np.asarray(obs_xy, dtype=np.float32).reshape(-1, 2)
        by_keyframe = np.lexsort((obs_point, obs_keyframe))
        by_point = np.lexsort((obs_keyframe, obs_point))
        metadata = dict(metadata or {})
        given = metadata.pop("local_descriptor", None) if descriptor is None else None
        descriptor = LocalDescriptor.of(descriptor if descriptor is not None else (given if given is not None else "sift"))
        dtype, dim = descriptor.dtype, descriptor.dim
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
        result = cls(list(keyframe_names), list(cameras), arrays, units=units, metadata=metadata, descriptor=descriptor)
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

    def observation_keyframes(self) -> np.ndarray:
        """The keyframe of each observation (int64), in the keyframe-major order the map keeps them
        (parallel to ``keyframe_obs_point`` / ``keyframe_obs_xy``)."""
        return np.repeat(np.arange(self.num_keyframes), np.diff(np.asarray(self.keyframe_obs_indptr)))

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
        """The manifest's ``local_descriptor`` record (see :mod:`hierloc.map.schema`)."""
        return self.descriptor.record("keyframe_obs_descriptor" in self.arrays)

    @property
    def local_descriptor_kind(self) -> str:
        """``sift``, ``rootsift`` or ``xfeat``: what ``points_descriptor`` (and the observations') hold."""
        return self.descriptor.kind

    @property
    def retrieval_source(self) -> str:
        """What retrieves on this map: its own graph (issue 32), the shipped student, or nothing."""
        if "retrieval_graph_onnx" in self.arrays:
            return "the map's own retrieval graph (retrieval_graph_onnx)"
        return "the shipped student" if "keyframe_global_pca" in self.arrays else "none (no keyframe descriptors)"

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
            merged[name] = np.ascontiguousarray(value, dtype=self.descriptor.dtype if dtype == LOCAL else dtype)
        result = Map(self.keyframe_names, self.cameras, merged, self.units, dict(self.metadata), self.path, self.descriptor)
        result.validate(Path("<in memory>"))
        return result

    # --- validation -------------------------------------------------------------------------
    def _dims(self) -> dict[str, int]:
        dims = {"K": self.num_keyframes, "P": self.num_points, "O": self.num_observations, "F": self.descriptor.dim}
        dims["S"] = len(self.descriptor.scales)
        dims["K+1"] = dims["K"] + 1
        dims["P+1"] = dims["P"] + 1
        if "pca_components" in self.arrays:
            dims["D"], dims["d"] = (int(v) for v in self.arrays["pca_components"].shape)
        elif "keyframe_global_descriptors" in self.arrays:
            dims["D"] = int(self.arrays["keyframe_global_descriptors"].shape[-1])
        if "retrieval_graph_onnx" in self.arrays:  # a byte string: any length
            dims["G"] = int(self.arrays["retrieval_graph_onnx"].shape[0])
        if "d" not in dims and "keyframe_global_pca" in self.arrays:
            dims["d"] = int(self.arrays["keyframe_global_pca"].shape[-1])
        for name in ("thumbnail_pca_components", "keyframe_thumbnail_pca"):
            if "t" not in dims and name in self.arrays:
                dims["t"] = int(self.arrays[name].shape[-1])
        if "match_words" in self.arrays:
            dims["W"] = int(self.arrays["match_words"].shape[0])
        return dims

    def _check_words(self, root: Path) -> None:
        """The matching vocabulary comes whole (words and each point's word), each word in range."""
        has_words, has_points = "match_words" in self.arrays, "points_word" in self.arrays
        if has_words != has_points:
            missing = "points_word" if has_words else "match_words"
            raise fail(root / f"{missing}.npy", "the matching vocabulary needs both match_words and points_word; this one is missing")
        if has_words:
            words = np.asarray(self.arrays["points_word"])
            count = int(self.arrays["match_words"].shape[0])
            if len(words) and (words.min() < 0 or words.max() >= count):
                raise fail(
                    root / "points_word.npy",
                    f"word index out of range: values span {int(words.min())}..{int(words.max())}, valid 0..{count - 1}",
                )

    def _check_thumbnail(self, root: Path) -> None:
        """The thumbnail descriptor (issue 32) comes whole: its keyframe array, PCA and projections."""
        names = THUMBNAIL_ARRAYS
        present = [name in self.arrays for name in names]
        if any(present) and not all(present):
            missing = names[present.index(False)]
            raise fail(root / f"{missing}.npy", "the thumbnail descriptor needs all of " + ", ".join(names) + "; this one is missing")

    def _check_scaled(self, root: Path) -> None:
        scales = self.descriptor.scales
        if bool(scales) != ("points_descriptor_scaled" in self.arrays):
            raise fail(
                root / "points_descriptor_scaled.npy",
                f"local_descriptor scales {short(list(scales))} but the array is {'there' if not scales else 'missing'}",
            )

    def validate(self, root: Path) -> None:
        """Check dtypes, shapes, index ranges, CSR structure and finite values."""
        root = Path(root)
        for name in REQUIRED_ARRAYS:
            if name not in self.arrays:
                raise fail(root / f"{name}.npy", "required array is missing")
        self._check_scaled(root)
        dims = self._dims()
        for name, array in self.arrays.items():
            if name not in ALL_ARRAYS:
                raise fail(root / f"{name}.npy", "unknown array name")
            dtype, shape = ALL_ARRAYS[name]
            if dtype == LOCAL:
                dtype = self.descriptor.dtype
            where = root / f"{name}.npy"
            if array.dtype != np.dtype(dtype):
                raise fail(where, f"dtype is {array.dtype}, expected {dtype}")
            expected = tuple(dims[s] if isinstance(s, str) else s for s in shape)
            if array.shape != expected:
                raise fail(where, f"shape is {array.shape}, expected {expected}")
            if array.dtype.kind == "f" and array.size and not np.isfinite(array).all():
                bad = int(np.flatnonzero(~np.isfinite(array.reshape(len(array), -1)).all(axis=1))[0])
                raise fail(where, f"non-finite value (NaN or inf) at row {bad}")
        if len(self.arrays["keyframe_camera"]) and (
            self.arrays["keyframe_camera"].min() < 0 or self.arrays["keyframe_camera"].max() >= len(self.cameras)
        ):
            raise fail(root / "keyframe_camera.npy", f"camera index outside 0..{len(self.cameras) - 1}")
        self._check_words(root)
        self._check_thumbnail(root)
        check_csr(root, "keyframe_obs", self.arrays["keyframe_obs_indptr"], self.arrays["keyframe_obs_point"], dims["P"])
        check_csr(root, "point_obs", self.arrays["point_obs_indptr"], self.arrays["point_obs_keyframe"], dims["K"])
        check_csr_directions_agree(root, self.arrays)
        if not isinstance(self.units, str) or not self.units:
            raise fail(root / MANIFEST, f"units must be a name (metres, arbitrary, ...), got {short(self.units)}")
        if len(set(self.keyframe_names)) != len(self.keyframe_names):
            raise fail(root / MANIFEST, "keyframe names are not unique")
        rotations = self.arrays["keyframe_world_from_camera"][:, :3, :3]
        if len(rotations):
            orthogonality = np.abs(np.einsum("kij,kil->kjl", rotations, rotations) - np.eye(3)).max()
            if orthogonality > 1e-5:
                raise fail(root / "keyframe_world_from_camera.npy", "a rotation is not orthonormal")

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
        """Write the map atomically to ``path`` (a directory), replacing the hierloc map there;
        anything else there is refused, never deleted (:func:`hierloc.map.store.write_map_dir`)."""
        path = Path(path)
        self.validate(path)
        write_map_dir(path, self.manifest(), self.arrays)
        self.path = path
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, verify: bool = True, mmap: bool = True, strict: bool = False) -> "Map":
        """Load and validate a map, checking every file's sha256 (``verify=False`` skips it;
        ``strict``: a manifest without its own checksum fails): :func:`hierloc.map.store.read_map_dir`."""
        path = Path(path)
        manifest, arrays, integrity = read_map_dir(path, verify=verify, mmap=mmap, strict=strict)
        manifest_path = path / MANIFEST
        try:
            cameras = [Camera.from_dict(c) for c in manifest["cameras"]]
        except (KeyError, TypeError, ValueError) as error:
            raise fail(manifest_path, f"bad camera ({short(str(error), 200)})") from None
        metadata = dict(manifest.get("metadata") or {})
        metadata.pop("local_descriptor", None)
        if manifest.get("global_descriptor") is not None:
            metadata["global_descriptor"] = manifest["global_descriptor"]
        if not isinstance(manifest.get("local_descriptor"), dict):
            raise fail(manifest_path, "no local_descriptor record")
        descriptor = LocalDescriptor.from_manifest(manifest["local_descriptor"], manifest_path)
        result = cls(
            list(manifest["keyframes"]),
            cameras,
            arrays,
            units=str(manifest.get("units", "unknown")),
            metadata=metadata,
            path=path,
            descriptor=descriptor,
        )
        result.validate(path)
        counts = manifest["counts"]
        if counts != {"keyframes": result.num_keyframes, "points": result.num_points, "observations": result.num_observations}:
            raise fail(manifest_path, f"counts {short(counts, 200)} do not match the arrays")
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
            # the keyframes' thumbnails (issue 32), fused with the network by retrieval.thumbnail_weight; null: none
            "thumbnail_descriptor": self.metadata.get("thumbnail_descriptor") if "keyframe_thumbnail_pca" in self.arrays else None,
            "retrieval": self.retrieval_source,
            "integrity": self.integrity,
        }


def verify_map(path: str | os.PathLike) -> Map:
    """Full checks: everything :meth:`Map.load` checks, and a manifest without its checksum fails."""
    return Map.load(path, verify=True, strict=True)


#: the least a map must hold to localize anything: two keyframes, and more 3D points than a pose
#: needs inliers (the profiles' localizer.min_inliers is 12); fewer is an empty or degenerate map
MIN_MAP_KEYFRAMES = 2
MIN_MAP_POINTS = 20


def degenerate_problem(m: Map) -> str:
    """Why a map cannot localize anything ("" when it can): too few keyframes or points, or no
    keyframe that sees enough points for a pose. No build writes such a map; ``map verify`` says so."""
    if m.num_keyframes < MIN_MAP_KEYFRAMES:
        return f"{m.num_keyframes} keyframe(s); a map needs at least {MIN_MAP_KEYFRAMES}"
    if m.num_points < MIN_MAP_POINTS:
        return f"{m.num_points} point(s); a map needs at least {MIN_MAP_POINTS} to localize (a pose needs 12 inliers)"
    observed = np.diff(np.asarray(m.arrays["keyframe_obs_indptr"]))  # points each keyframe sees
    if not len(observed) or observed.max() < 12:
        return f"no keyframe sees 12 points or more (the most: {int(observed.max()) if len(observed) else 0}); no query could be localized"
    return ""


def check_not_degenerate(m: Map, where) -> None:
    """Refuse (:class:`MapError`) to write or pass an empty or degenerate map (:func:`degenerate_problem`)."""
    problem = degenerate_problem(m)
    if problem:
        raise MapError(f"{where}: degenerate map: {problem}; not written")


def _indptr(rows: np.ndarray, num_rows: int) -> np.ndarray:
    if len(rows) and (rows.min() < 0 or rows.max() >= num_rows):
        raise MapError(f"observation index outside 0..{num_rows - 1}")
    counts = np.bincount(rows, minlength=num_rows) if len(rows) else np.zeros(num_rows, dtype=np.int64)
    indptr = np.zeros(num_rows + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    return indptr
