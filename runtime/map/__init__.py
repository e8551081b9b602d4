"""The localization map: :class:`Map` (:mod:`.model`), its format and rules (:mod:`.schema`),
its directory on disk (:mod:`.store`), the :class:`Keyframe` every builder takes (:mod:`.keyframe`).
The format is described in :mod:`hierloc.map.schema`."""

from .keyframe import Keyframe, keyframe_list
from .model import Map, verify_map
from .schema import (
    ALL_ARRAYS,
    FORMAT,
    FORMAT_VERSION,
    LOCAL_DESCRIPTOR_KINDS,
    LOCAL_DESCRIPTORS,
    MANIFEST,
    MANIFEST_CHECKSUM,
    OPTIONAL_ARRAYS,
    REQUIRED_ARRAYS,
    LocalDescriptor,
    MapError,
    local_descriptor_info,
    upgrade_v1,
)
from .store import check_can_save

__all__ = [
    "ALL_ARRAYS",
    "FORMAT",
    "FORMAT_VERSION",
    "LOCAL_DESCRIPTORS",
    "LOCAL_DESCRIPTOR_KINDS",
    "MANIFEST",
    "MANIFEST_CHECKSUM",
    "OPTIONAL_ARRAYS",
    "REQUIRED_ARRAYS",
    "Keyframe",
    "LocalDescriptor",
    "Map",
    "MapError",
    "check_can_save",
    "keyframe_list",
    "local_descriptor_info",
    "upgrade_v1",
    "verify_map",
]
