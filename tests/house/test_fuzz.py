"""Fuzz the two loaders that read files an operator (or an attacker) hands hierloc: the map
loader and the profile loader. Random byte flips, truncations and structured JSON/YAML
mutations, a few hundred cases each, seeded (a failure names its case and reproduces).

The contract: a clean error of the loader's own type (MapError, ProfileError) or a result that
is right; never another exception, never a hang, never a corrupted map that loads."""

from __future__ import annotations

import json
import random
import shutil
import time
from importlib import resources

import numpy as np
import pytest
import yaml
from helpers import assert_same, mutate_bytes, small_map

from hierloc.config import MAX_MESSAGE_CHARS, Profile, ProfileError, load_profile
from hierloc.map import MANIFEST, Map, MapError
from hierloc.map import schema as map_schema

MAP_CASES = 300
PROFILE_CASES = 300
WEIRD_VALUES = [
    None,
    True,
    False,
    0,
    -1,
    1,
    2**31,
    2**63,
    -(2**63),
    10**30,
    0.5,
    -0.0,
    1e308,
    "",
    "x",
    "../../etc/passwd",
    "/etc/hostname",
    [],
    [1, "a"],
    {},
    {"a": {"b": []}},
    "NaN",
]


def _paths(value, prefix=()):
    """Every path (tuple of keys/indices) into a JSON-like value."""
    yield prefix
    if isinstance(value, dict):
        for key, item in value.items():
            yield from _paths(item, (*prefix, key))
    elif isinstance(value, list):
        for index, item in enumerate(value[:6]):
            yield from _paths(item, (*prefix, index))


def _mutate_tree(rng: random.Random, tree):
    paths = [p for p in _paths(tree) if p]
    if not paths:
        return WEIRD_VALUES[rng.randrange(len(WEIRD_VALUES))]
    path = paths[rng.randrange(len(paths))]
    parent = tree
    for key in path[:-1]:
        parent = parent[key]
    action = rng.randrange(4)
    if action == 0 and isinstance(parent, dict):
        del parent[path[-1]]
    elif action == 1:
        nested = WEIRD_VALUES[rng.randrange(len(WEIRD_VALUES))]
        for _ in range(rng.choice([1, 5, 40])):
            nested = [nested] if rng.random() < 0.5 else {"k": nested}
        parent[path[-1]] = nested
    else:
        parent[path[-1]] = WEIRD_VALUES[rng.randrange(len(WEIRD_VALUES))]
    return tree


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    original = small_map(seed=7, num_points=24)
    original.save(root / "map")
    return original, root / "map"


def test_fuzz_map_loader(pristine, tmp_path):
    original, source = pristine
    files = sorted(p.name for p in source.iterdir())
    rng = random.Random(20261215)
    started = time.perf_counter()
    outcomes = {"refused": 0, "loaded": 0, "forged": 0}
    for case in range(MAP_CASES):
        target = tmp_path / f"case{case}"
        shutil.copytree(source, target)
        forged = False
        if rng.random() < 0.4:  # structured: mutate the manifest's JSON
            manifest = json.loads((target / MANIFEST).read_text())
            manifest = _mutate_tree(rng, manifest)
            if isinstance(manifest, dict) and rng.random() < 0.5:
                # A forger who also fixes the manifest's checksum: only the shape and content
                # checks stand between this and the localizer.
                manifest[map_schema.MANIFEST_CHECKSUM] = map_schema.manifest_checksum(manifest)
                forged = True
            (target / MANIFEST).write_text(json.dumps(manifest))
        else:  # raw: flip, truncate or overwrite bytes of one file
            name = files[rng.randrange(len(files))]
            (target / name).write_bytes(mutate_bytes(rng, (target / name).read_bytes()))
        try:
            loaded = Map.load(target)
        except MapError as error:
            outcomes["refused"] += 1
            assert str(target) in str(error), f"case {case}: the error does not name the map: {error}"
            assert len(str(error)) < 1000, f"case {case}: message of {len(str(error))} characters"
        except Exception as error:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case}: {type(error).__name__} instead of MapError: {error}")
        else:
            if forged:
                outcomes["forged"] += 1
                loaded.validate(target)  # a deliberate, consistent edit: still a valid map
            else:
                outcomes["loaded"] += 1  # only a harmless change (e.g. JSON whitespace) may load
                assert_same(original, loaded)
                assert loaded.metadata == original.metadata, f"case {case}"
        shutil.rmtree(target)
    assert time.perf_counter() - started < 60  # seconds in CI, not minutes: a hang fails
    assert outcomes["refused"] > MAP_CASES // 2, outcomes


def _shipped_texts() -> dict[str, str]:
    folder = resources.files("hierloc.profiles")
    return {p.name: p.read_text() for p in folder.iterdir() if p.name.endswith(".yaml")}


def test_fuzz_profile_loader(tmp_path):
    texts = _shipped_texts()
    names = sorted(texts)
    rng = random.Random(1215)
    started = time.perf_counter()
    outcomes = {"refused": 0, "loaded": 0}
    for case in range(PROFILE_CASES):
        text = texts[names[rng.randrange(len(names))]]
        kind = rng.randrange(4)
        if kind == 0:
            data = mutate_bytes(rng, text.encode())
        elif kind == 1:  # structured: a weird value (or a deep nest) at a random key
            tree = yaml.safe_load(text)
            data = yaml.safe_dump(_mutate_tree(rng, tree)).encode()
        elif kind == 2:  # a numeric value swapped for an extreme one
            tree = yaml.safe_load(text)
            sections = [k for k, v in tree.items() if isinstance(v, dict) and v]
            if sections:
                section = tree[rng.choice(sections)]
                section[rng.choice(sorted(section))] = rng.choice(
                    [float("inf"), float("-inf"), float("nan"), 1e20, -1e20, 10**18, -5, 0, 0.0, 1e-300]
                )
            data = yaml.safe_dump(tree).encode()
        else:  # hostile constructs
            data = rng.choice(
                [
                    b"a: &x [1, 2]\nb: *x\n",
                    b"base: " + rng.choice([b"/etc/passwd", b"p.yaml", b"../../x", b"default", b"nope", b"[1]"]) + b"\n",
                    b"!!python/object/apply:os.system ['true']\n",
                    b"features: " + b"[" * 5000 + b"]" * 5000 + b"\n",
                    b"\xff\xfe\x00garbage",
                    text.encode() + b"\nextra_section:\n  x: 1\n",
                ]
            )
        path = tmp_path / "p.yaml"
        path.write_bytes(data)
        try:
            profile = load_profile(path)
        except ProfileError as error:
            outcomes["refused"] += 1
            assert len(str(error)) <= MAX_MESSAGE_CHARS + 200, f"case {case}: {len(str(error))} characters"
        except Exception as error:  # noqa: BLE001 - the point of the test
            pytest.fail(f"case {case}: {type(error).__name__} instead of ProfileError: {error!r:.300}\n{data[:300]!r}")
        else:
            outcomes["loaded"] += 1
            assert isinstance(profile, Profile)
            profile.validate()
            for section in (profile.features, profile.matching, profile.pose, profile.retrieval, profile.profiler):
                for value in vars(section).values():
                    if isinstance(value, float):
                        assert np.isfinite(value), f"case {case}"
    assert time.perf_counter() - started < 60
    assert outcomes["refused"] > PROFILE_CASES // 4 and outcomes["loaded"] > 0, outcomes
