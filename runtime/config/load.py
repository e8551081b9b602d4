"""Profiles and device cost models from files: shipped ones by name, a user's by path, ``base:``
chains, size and encoding caps, YAML through the one safe reader."""

from __future__ import annotations

import dataclasses
import os
from importlib import resources
from pathlib import Path

from ..safe_yaml import YamlRefused, load_yaml
from .device import DeviceConfig
from .fields import MAX_BASE_DEPTH, MAX_PROFILE_BYTES, ProfileError, _build, _cap, _check_ranges, _short
from .sections import Profile, from_dict, to_dict


def _read_yaml(path: Path) -> dict:
    try:
        with open(path, "rb") as handle:
            raw = handle.read(MAX_PROFILE_BYTES + 1)
    except FileNotFoundError:
        raise ProfileError(f"{path}: profile file not found") from None
    except IsADirectoryError:
        raise ProfileError(f"{path}: is a directory, not a profile file") from None
    except OSError as error:
        raise ProfileError(f"{path}: cannot read ({error.strerror or type(error).__name__})") from None
    if len(raw) > MAX_PROFILE_BYTES:
        raise ProfileError(f"{path}: larger than {MAX_PROFILE_BYTES} bytes: not a profile")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise ProfileError(f"{path}: not UTF-8 text (byte {error.start})") from None
    try:
        data = load_yaml(text)
    except YamlRefused as error:
        raise ProfileError(_cap(f"{path}: not valid YAML ({error})")) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ProfileError(f"{path}: a profile must be a mapping of sections, got {type(data).__name__}")
    return data


def _shipped_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("hierloc.profiles").iterdir() if p.name.endswith(".yaml"))


def profile_path(name_or_path: str | os.PathLike, relative_to: Path | None = None) -> Path:
    """A shipped profile by name (``default``, ``fast``, ...) or a path to a ``.yaml`` file.

    ``relative_to``: the folder a ``base:`` path is read from (the profile naming it)."""
    text = str(name_or_path)
    if text.endswith((".yaml", ".yml")):
        path = Path(text).expanduser()
        return path if path.is_absolute() or relative_to is None else relative_to / path
    if os.sep in text or "/" in text or text.startswith("."):
        raise ProfileError(f"profile {_short(text)}: name a shipped profile ({', '.join(_shipped_names())}) or a .yaml file")
    shipped = resources.files("hierloc.profiles") / f"{text}.yaml"
    if not shipped.is_file():
        raise ProfileError(f"no shipped profile named {_short(text)}; available: {_shipped_names()}")
    return Path(str(shipped))


def load_profile(name_or_path: str | os.PathLike = "default") -> Profile:
    return _load(profile_path(name_or_path), [])


def _shipped_devices() -> list[str]:
    folder = resources.files("hierloc.profiles") / "devices"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml")) if folder.is_dir() else []


def device_path(name_or_path: str | os.PathLike, relative_to: Path | None = None) -> Path:
    """A shipped device cost model by name (``x86-2core``: ``profiles/devices/NAME.yaml``) or a ``.yaml`` path."""
    text = str(name_or_path)
    if text.endswith((".yaml", ".yml")):
        path = Path(text).expanduser()
        return path if path.is_absolute() or relative_to is None else relative_to / path
    shipped = resources.files("hierloc.profiles") / "devices" / f"{text}.yaml"
    if os.sep in text or "/" in text or text.startswith(".") or not shipped.is_file():
        raise ProfileError(f"device {_short(text)}: name a shipped device ({', '.join(_shipped_devices())}) or a .yaml file")
    return Path(str(shipped))


def load_device(name_or_path: str | os.PathLike, relative_to: Path | None = None) -> DeviceConfig:
    """A device cost model file (what ``hierloc calibrate`` writes): the :class:`DeviceConfig`
    fields at the top level, validated; a profile given instead is refused by name."""
    path = device_path(name_or_path, relative_to)
    data = _read_yaml(path)
    device_keys = {f.name for f in dataclasses.fields(DeviceConfig)}  # name and matching are both
    sections = sorted(set(data) & ({f.name for f in dataclasses.fields(Profile)} | {"base"}) - device_keys)
    if sections:
        raise ProfileError(f"{path}: a profile (sections {', '.join(sections)}), not a device cost model (hierloc calibrate writes those)")
    try:
        device = _build(DeviceConfig, data, "")
        _check_ranges(device)
        device.validate()
    except ProfileError as error:
        raise ProfileError(_cap(f"{path}: {error}")) from None
    return device


def _load(path: Path, chain: list[Path]) -> Profile:
    try:
        key = path.resolve()
    except (OSError, RuntimeError):
        key = path
    if key in chain:
        cycle = " -> ".join(str(p) for p in [*chain, key])
        raise ProfileError(_cap(f"{path}: base profiles form a cycle ({cycle})"))
    if len(chain) >= MAX_BASE_DEPTH:
        raise ProfileError(f"{path}: base profiles nest deeper than {MAX_BASE_DEPTH}")
    data = _read_yaml(path)
    merged: dict = {}
    base = data.get("base")
    if base is not None:
        if not isinstance(base, str) or not base:
            raise ProfileError(f"{path}: base must name a shipped profile or a .yaml file, got {_short(base)}")
        try:
            base_path = profile_path(base, relative_to=path.parent)
        except ProfileError as error:
            raise ProfileError(_cap(f"{path}: base: {error}")) from None
        merged = to_dict(_load(base_path, [*chain, key]))
    for name, value in data.items():
        if isinstance(value, dict) and isinstance(merged.get(name), dict):
            merged[name] = {**merged[name], **value}
        else:
            merged[name] = value
    try:
        return from_dict(merged, str(path))
    except ProfileError as error:
        message = str(error)
        raise ProfileError(_cap(message if message.startswith(str(path)) else f"{path}: {message}")) from None
