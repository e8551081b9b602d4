"""Whether a map and a profile can work together: refused when the localizer is built (naming
both sides and the shipped profile that fits the map), never discovered frame by frame.

hloc matches RootSIFT queries against a SIFT database without a word, and reports bad recall;
this module is what keeps that from happening here.
"""

from __future__ import annotations

from ..config import _shipped_names, load_profile


def profile_descriptor_kind(features) -> str:
    """The map ``local_descriptor.kind`` a profile's ``features`` section matches."""
    if features.kind == "xfeat":
        return "xfeat"
    return "rootsift" if features.root_sift else "sift"


def _settings_of(kind: str) -> str:
    if kind == "xfeat":
        return "features.kind = 'xfeat'"
    return f"features.kind = 'sift', features.root_sift = {kind == 'rootsift'!r}"


def _shipped_profile_for(kind: str) -> str | None:
    """The first shipped profile (``default`` first) whose features match a map of ``kind``."""
    for name in sorted(_shipped_names(), key=lambda n: n != "default"):
        try:
            if profile_descriptor_kind(load_profile(name).features) == kind:
                return name
        except ValueError:
            continue
    return None


# What the check compares, and why:
# - kind (sift / rootsift / xfeat: features.kind and features.root_sift): checked. The three live
#   in different spaces (XFeat's are not even of SIFT's dimension); L2 distances and the ratio test
#   between them mean nothing, so matching would silently degrade.
# - XFeat weights (local_descriptor.descriptor_space vs the graph's hierloc.descriptor_space):
#   checked; another network's descriptors are another space.
# - resize_max: not checked. Descriptors are scale-normalised (SIFT) or computed at the working
#   size either way (XFeat), and a map may be built at another resolution on purpose
#   (build.resize_max); only keypoint scales differ.
# - xfeat_input_scale and the map's descriptor_scales: not checked, as resize_max: they set the
#   scale the network sees, not the descriptor space (queries that see the scene smaller than the
#   keyframes did are what descriptor_scales are for).
# - max_keypoints, contrast_threshold, edge_threshold, detection_threshold, xfeat_subpixel: not
#   checked. They choose which keypoints are found and where (sub-pixel), not how a keypoint is
#   described (the map records them in local_descriptor.settings).
def check_map_descriptors(map, profile, descriptor_space: str | None = None) -> None:
    """Refuse (``ValueError``, naming both sides and a shipped profile that fits the map) a profile
    whose local features cannot be matched against the map's descriptors.

    The map's kind is its ``local_descriptor.kind`` (always recorded since map format version 2;
    :func:`hierloc.map.upgrade_v1` says what an older map holds). ``descriptor_space``: what the
    profile's XFeat graph says its descriptors come from, when known."""
    where = f"map {map.path}" if getattr(map, "path", None) else "the map"
    local = map.local_descriptor
    kind = local["kind"]
    wanted = profile_descriptor_kind(profile.features)
    if kind != wanted:
        fits = _shipped_profile_for(kind)
        use = f"--profile {fits}" if fits else f"a profile with {_settings_of(kind)}"
        raise ValueError(
            f"{where} holds {kind} descriptors ({local['dim']}-d {local['dtype']}; built with {_settings_of(kind)}) "
            f"but the profile {profile.name!r} has {_settings_of(wanted)}: its point descriptors cannot be matched; "
            f"localize with {use}, or rebuild the map with this profile (`hierloc map build --profile {profile.name}`)"
        )
    recorded = local.get("descriptor_space")
    if kind == "xfeat" and descriptor_space and recorded and recorded != descriptor_space:
        model = (local.get("settings") or {}).get("xfeat_model")
        built_with = f" (built with features.xfeat_model: {model})" if model else ""
        raise ValueError(
            f"{where} holds XFeat descriptors of {recorded}{built_with} but the profile {profile.name!r} "
            f"(features.xfeat_model: {profile.features.xfeat_model}) gives {descriptor_space}: use the map's "
            f"model, or rebuild the map with this model (`hierloc map build --profile {profile.name}`)"
        )
    if profile.matching.descriptors == "observations" and not map.has("keyframe_obs_descriptor"):
        raise ValueError(
            f"{where}: has no per-observation descriptors (keyframe_obs_descriptor; a map from an older "
            "hierloc), which matching.descriptors: observations needs: rebuild it with `hierloc map build` "
            "or `hierloc map import-colmap`, or use matching.descriptors: medoid"
        )
