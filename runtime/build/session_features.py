"""A session's features, once (issue 29, ``hierloc map update``): :class:`FeatureCache` is the localizer's
extractor that reads the features files the session's features tasks wrote
(:func:`hierloc.build.extend.session_features`) or extracts a frame once per setting, and
:class:`CachedGlobalModel` the retrieval network that computes each image's global descriptor once
(or reads it from those files): across the update's rounds and for the new keyframes' files."""

from __future__ import annotations

import numpy as np

from ..geometry import Camera


class FeatureCache:
    """The localizer's extractor, once per frame: the features of the frame named by :attr:`frame`
    at a given (resize_max, max_keypoints) are extracted the first time and returned from here after
    (a later round's localization, a relocalization of the same frame). :attr:`features` keeps, per
    frame, those extracted at the map build's setting (``build_setting``): the update's new keyframes
    take them as they are (:func:`hierloc.build.extend.extend_map`'s ``known_features``)."""

    def __init__(self, extractor, build_setting: tuple[int, int]):
        self.extractor = extractor
        self.build_setting = build_setting
        # the map's contrast threshold (the extractor's): a call without one, or with it, is the build's
        self.build_contrast = getattr(getattr(extractor, "config", None), "contrast_threshold", None)
        self.frame: str | None = None
        self.extracted = 0  # calls that reached the extractor
        self.networked = 0  # calls that reached a retrieval network (global descriptors)
        self.loaded = 0  # features read from the session's features files
        self._files: dict = {}
        self._by_digest: dict[bytes, str] = {}
        self._files_sha256: str | None = None
        self._by_setting: dict = {}
        self.features: dict = {}
        self._digest: dict[str, bytes] = {}  # frame -> its image's digest (the image the prior sees too)
        self._global: dict[tuple[str, bytes], np.ndarray] = {}  # (model sha256, image digest) -> raw descriptor

    def __getattr__(self, name):  # kind, descriptor_dim, config, warm_up, ... of the extractor
        return getattr(self.extractor, name)

    def __call__(self, image, camera=None, resize_max=None, max_keypoints=None, contrast_threshold=None):
        contrast_threshold = self.build_contrast if contrast_threshold is None else contrast_threshold
        key = (self.frame, resize_max, max_keypoints, contrast_threshold)
        # the build's own features: at its size and keypoints, at the map's contrast (a stream asks for its own)
        at_build = (resize_max, max_keypoints) == self.build_setting and contrast_threshold == self.build_contrast
        if self.frame is None:  # the localizer's warm-up: no frame of the session
            return self.extractor(image, camera, resize_max=resize_max, max_keypoints=max_keypoints, contrast_threshold=contrast_threshold)
        if self.frame not in self._digest and isinstance(image, np.ndarray):
            self._digest[self.frame] = _digest(image)
        if key not in self._by_setting and at_build and self.frame in self._files:
            loaded = self._load(self.frame, image)
            if loaded is not None:
                self._by_setting[key] = loaded
        if key not in self._by_setting:
            features = self.extractor(
                image, camera, resize_max=resize_max, max_keypoints=max_keypoints, contrast_threshold=contrast_threshold
            )
            self.extracted += 1
            self._by_setting[key] = features
            if at_build:
                self.features[self.frame] = features
        return self._by_setting[key]

    def preload(self, files: dict, global_sha256: str | None) -> None:
        """Features files (name -> path, :func:`hierloc.build.extend.session_features`) extracted at the
        build's setting before the localization: read instead of extracting; their global descriptors
        (computed with the model whose graph has ``global_sha256``) serve that model's calls."""
        self._files, self._files_sha256 = dict(files), global_sha256

    def note(self, name: str, image) -> None:
        """Frame ``name`` is ``image``: the retrieval network's calls on it find its features file's descriptor."""
        digest = _digest(image)
        self._digest[name], self._by_digest[digest] = digest, name

    def file_global_descriptor(self, sha256: str, digest: bytes):
        """The global descriptor in the features file of the frame whose image has ``digest``, when the
        files' model is the one whose graph has ``sha256`` (else None)."""
        name = self._by_digest.get(digest)
        if name not in self._files or sha256 != self._files_sha256:
            return None
        from .graph import _load_some

        return _load_some(self._files[name], ("global_descriptor",)).get("global_descriptor")

    def _load(self, name: str, image):
        from ..features import Features
        from .graph import _load_some

        data = _load_some(self._files[name], ("keypoints", "descriptors", "scales", "camera"))
        if "keypoints" not in data or "scales" not in data:  # the task could not read the image: the localization says why
            return None
        camera = Camera.from_string(str(data["camera"]))
        features = Features(data["keypoints"], data["descriptors"], data["scales"], camera, camera.width / image.shape[1])
        self.loaded += 1
        return features

    def cached_model(self, model) -> CachedGlobalModel:
        """``model`` (a retrieval network) computing each image's descriptor once across rounds."""
        return CachedGlobalModel(model, self)

    def global_descriptor(self, name: str, sha256: str | None) -> np.ndarray | None:
        """The raw global descriptor the localization computed for frame ``name`` with the model
        whose graph has ``sha256`` (None: not computed, or with another model)."""
        digest = self._digest.get(name)
        return None if digest is None or sha256 is None else self._global.get((sha256, digest))


def _digest(image) -> bytes:
    import hashlib

    array = np.ascontiguousarray(image)
    return hashlib.sha1(array.view(np.uint8).reshape(-1)).digest() + repr(array.shape).encode()


class CachedGlobalModel:
    """A retrieval network (:class:`hierloc.localize.retrieval.GlobalDescriptorModel`) that keeps each
    image's descriptor in the :class:`FeatureCache`, keyed by the image's digest, not the frame's name:
    a stream's prior job may still run on frame k while frame k+1 is being extracted. A later round
    relocalizing the frame, and the features file of a new keyframe, take it from there."""

    def __init__(self, model, cache: FeatureCache):
        self.model = model
        self.cache = cache

    def __getattr__(self, name):  # info, dim, providers, ... of the model
        return getattr(self.model, name)

    def __call__(self, image):
        key = (self.model.info.sha256, _digest(image))
        if key not in self.cache._global:
            known = self.cache.file_global_descriptor(*key)
            if known is None:
                known = np.array(self.model(image), dtype=np.float32)  # the model's buffer is reused
                self.cache.networked += 1
            self.cache._global[key] = known
        return self.cache._global[key]


def make_feature_cache(profile) -> FeatureCache:
    from ..features import make_extractor

    features = profile.map_features()  # a session's frames become keyframes: the map's features
    return FeatureCache(make_extractor(features, profile.retrieval), (int(features.resize_max), int(features.max_keypoints)))
