"""Typed configuration: a profile is a set of dataclasses loaded from ``profiles/*.yaml``.

``load_profile("default")`` reads the profile shipped with hierloc; a path reads a user's file.
A profile may name ``base: OTHER`` to start from another profile and override a few keys.
Unknown keys, wrong types and out-of-range values are refused with the file and key named.

The package: ``fields`` (typed fields and their checks), ``device`` (device cost models), ``sections``
(the profile's sections and rules), ``load`` (files); every name is re-exported here."""

from __future__ import annotations

from .device import KNOB_FIELDS, DeviceConfig, GovernorSetting, Knobs, MatchingCost, TrackingRung  # noqa: F401
from .fields import (  # noqa: F401
    MAX_BASE_DEPTH,
    MAX_MESSAGE_CHARS,
    MAX_PROFILE_BYTES,
    ProfileError,
    _build,
    _cap,
    _check,
    _check_choices,
    _check_ranges,
    _choice_message,
    _coerce,
    _num,
    _short,
)
from .load import _load, _read_yaml, _shipped_devices, _shipped_names, device_path, load_device, load_profile, profile_path  # noqa: F401
from .sections import (  # noqa: F401
    PLACE_POLICIES,
    PROFILE_RULES,
    BuildConfig,
    FeatureKind,
    FeaturesConfig,
    GovernorConfig,
    LocalizerConfig,
    MatchingConfig,
    PlacePolicy,
    PoseConfig,
    PriorSource,
    Profile,
    ProfilerConfig,
    ProfileRule,
    RetrievalConfig,
    StreamConfig,
    from_dict,
    to_dict,
)
