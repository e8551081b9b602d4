"""The refusals of ``hierloc-export``'s verbs, made before any work: an option given where its verb would
ignore it (alone or in that combination), a value out of its range, an input that is missing or not what
it must be. Each is one line naming the flag or the file (``hierloc.cli.run`` prints it, status 2).

No torch at import: ``hierloc-export --help`` and the refusals of the cheap checks stay fast.
"""

from __future__ import annotations

import re
from pathlib import Path

from hierloc.options import given_options

#: MobileNetV2's ``features`` blocks 0-17 of the student: ``--trainable-from 18`` trains none
ENCODER_BLOCKS = 18

#: what ``quantize`` reads only with ``--static``
STATIC_ONLY = ("calibration", "calibration_images", "exclude_queries", "fp32_blocks", "calibrate_method")


def refuse_given(args, dests, why: str) -> None:
    """ValueError naming those of ``dests`` given a value other than their default: ``why`` they do nothing."""
    given = given_options(args)
    flags = [given[d] for d in dests if d in given]
    if flags:
        raise ValueError(f"{', '.join(flags)} {'is' if len(flags) == 1 else 'are'} {why}; refused")


def refuse_same_file(path, flag: str, other, other_name: str) -> None:
    """``flag``'s ``path`` must not be ``other`` (the file it would overwrite)."""
    if Path(path).resolve() == Path(other).resolve():
        raise ValueError(f"{flag} {path} is {other_name}: it would be overwritten; write to another file")


def at_least(args, bounds: dict[str, int]) -> None:
    for name, low in bounds.items():
        value = getattr(args, name)
        if value < low:
            raise ValueError(f"--{name.replace('_', '-')} {value}: must be at least {low}")


def datasets_holding(folders: list[str]) -> list[Path]:
    """The dataset folders (those with a queries_with_intrinsics.txt) that image folders lie in:
    each folder's nearest such ancestor, itself included."""
    found: list[Path] = []
    for folder in folders:
        resolved = Path(folder).resolve()
        dataset = next((d for d in (resolved, *resolved.parents) if (d / "queries_with_intrinsics.txt").is_file()), None)
        if dataset is not None and dataset not in found:
            found.append(dataset)
    return found


def check_distill_options(args) -> None:
    """``distill``'s numbers in range, and no option given that this combination ignores."""
    if not 0 <= args.trainable_from <= ENCODER_BLOCKS:
        raise ValueError(f"--trainable-from {args.trainable_from}: 0 (every encoder block trains) to {ENCODER_BLOCKS} (none)")
    at_least(args, {"images_per_folder": 0, "augmentations": 0, "epochs": 0, "batch_size": 1})
    distill_input_size(args)
    for name in ("width", "lr", "encoder_lr"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} {getattr(args, name)}: must be above 0")
    if args.slice_weights and not args.weights:
        raise ValueError("--slice-weights slices the --weights, and none are given (random init); refused")
    if args.slice_weights and args.width == 1.0:
        raise ValueError("--slice-weights is for --width below 1.0 (at 1.0 the weights fit as they are); refused")
    if args.weights and args.width > 1.0:
        raise ValueError(f"--weights are MobileNetV2 at width 1.0: they cannot start --width {args.width:g} (slicing only drops channels)")
    if args.weights and args.width != 1.0 and not args.slice_weights:
        raise ValueError(
            "--weights are ImageNet MobileNetV2 at width 1.0: add --slice-weights to start another "
            "width from their leading channels, or drop --weights to train from scratch"
        )
    if args.epochs == 0:
        # the initialisation and the losses of epoch -1 read the clean images only, in batches of any size
        why = "for the training epochs, and --epochs 0 runs none (the initialisation only)"
        refuse_given(args, ("lr", "encoder_lr", "augmentations", "batch_size"), why)
    if args.trainable_from == ENCODER_BLOCKS:
        refuse_given(args, ("encoder_lr",), f"for the trained encoder blocks, and --trainable-from {ENCODER_BLOCKS} trains none")
    if args.include_queries:
        excluded = {Path(d).resolve() for d in args.exclude_queries or []}
        if not [d for d in datasets_holding(args.images) if d not in excluded]:
            raise ValueError(
                "--include-queries: no --images folder lies in a dataset with a queries_with_intrinsics.txt "
                "(other than those --exclude-queries names): there are no queries to include; refused"
            )


def check_distill_weights(args) -> None:
    """The ``--weights`` file loads into the student at ``--width`` (a wrong file fails now, not after the teacher)."""
    from .student import MobileNetVLAD, StudentConfig, load_imagenet_features, read_torch_file

    state = read_torch_file(args.weights)
    try:
        load_imagenet_features(MobileNetVLAD(StudentConfig(width=args.width, output_dim=1)), state, args.slice_weights)
    except ValueError as error:
        raise ValueError(f"{args.weights}: --weights do not fit the student: {error}") from None


def check_quantize(args) -> None:
    """The calibration options only with ``--static``, in range, their folders there."""
    refuse_same_file(args.out, "--out", args.model, "MODEL")
    if not args.static:
        refuse_given(args, STATIC_ONLY, "for --static (dynamic int8 needs no calibration)")
        return
    if not args.calibration:
        raise ValueError("--static needs --calibration DIR... (training images, never evaluation queries)")
    at_least(args, {"fp32_blocks": 0})
    if args.calibration_images < len(args.calibration):
        folders = len(args.calibration)
        raise ValueError(f"--calibration-images {args.calibration_images}: at least one a --calibration folder ({folders} given)")
    for folder in args.calibration:
        if not Path(folder).is_dir():
            raise FileNotFoundError(f"{folder}: --calibration folder not found")
    for dataset in args.exclude_queries or []:
        if not (Path(dataset) / "queries_with_intrinsics.txt").is_file():
            raise FileNotFoundError(f"{dataset}: --exclude-queries needs a dataset folder with queries_with_intrinsics.txt")


def xfeat_size(args) -> tuple[int, int]:
    """``(width, height)`` of ``xfeat``: ``--width`` and ``--height`` together, or read from ``--out``'s name;
    positive multiples of 32. One of the two alone, or a name that says another size, is refused."""
    match = re.search(r"(\d+)x(\d+)", Path(args.out).stem)
    named = (int(match[1]), int(match[2])) if match else None
    if (args.width is None) != (args.height is None):
        given = "--width" if args.width is not None else "--height"
        raise ValueError(f"{given} alone: give --width and --height together, or neither (the size is read from --out)")
    if args.width is None:
        if named is None:
            raise ValueError(f"{args.out}: give --width and --height, or name the file ..._WxH.onnx")
        width, height = named
    else:
        width, height = args.width, args.height
        if named is not None and named != (width, height):
            raise ValueError(f"--out {args.out} names {named[0]}x{named[1]}, --width/--height give {width}x{height}; refused")
    if width % 32 or height % 32 or width <= 0 or height <= 0:
        raise ValueError(f"XFeat input {width}x{height}: width and height must be positive multiples of 32")
    return width, height


def check_wheel(wheel) -> None:
    if wheel is not None and not Path(wheel).is_file():
        raise FileNotFoundError(f"{wheel}: --wheel file not found")


def resize_size(args) -> tuple[int, int]:
    match = re.fullmatch(r"(\d+)x(\d+)", args.size)
    if not match:
        raise ValueError(f"--size {args.size!r}: expected HEIGHTxWIDTH, e.g. 288x384")
    refuse_same_file(args.out, "--out", args.model, "MODEL")
    return int(match[1]), int(match[2])


def distill_input_size(args) -> tuple[int, int]:
    """``distill --input-size HxW``: multiples of 32 (the encoder's stride), at least 32."""
    match = re.fullmatch(r"(\d+)x(\d+)", args.input_size)
    if not match:
        raise ValueError(f"--input-size {args.input_size!r}: expected HEIGHTxWIDTH, e.g. 288x384")
    height, width = int(match[1]), int(match[2])
    if height < 32 or width < 32 or height % 32 or width % 32:
        raise ValueError(f"--input-size {args.input_size}: height and width must be multiples of 32 (the encoder's stride), at least 32")
    return height, width


def check_init_head(args) -> None:
    """``distill --init-head``: a graph whose head fits a student of ``--width`` (its projection's dimension is
    the graph's; the teacher's must match it, checked when the targets exist), before any work."""
    from .distill import load_head, read_head
    from .student import MobileNetVLAD, StudentConfig

    path = Path(args.init_head)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: --init-head graph not found")
    head = read_head(path)
    load_head(path, MobileNetVLAD(StudentConfig(width=args.width, output_dim=head["projection.weight"].shape[0])), head)


def check_train_retrieval(args) -> None:
    at_least(args, {"steps": 1, "batch_size": 1, "refresh_every": 1, "threads": 1, "augmentations": 0})
    if not 0 < args.positive_share <= 1 or args.lr <= 0 or args.temperature <= 0:
        raise ValueError("0 < --positive-share <= 1, --lr > 0 and --temperature > 0 are required")
