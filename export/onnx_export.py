"""ONNX export of the retrieval network, its parity check, metadata and int8 variant.

The graph has one input ``image`` (float32 1x1x480x640, see :data:`student.PREPROCESSING`) and
one output ``descriptor`` (float32 1xD, L2-normalised). hierloc's runtime reads the metadata
below and refuses a model without it (:mod:`hierloc.localize.retrieval`).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import warnings
from pathlib import Path

import numpy as np
import onnx
import onnx.numpy_helper
import torch

from hierloc.atomic import sha256_file, write_bytes_atomic

from .student import INPUT_HEIGHT, INPUT_WIDTH, PREPROCESSING, to_input

OPSET = 17  # the legacy exporter's highest; TensorRT 8.5+ (JetPack 5) parses it


def export_graph(module, args: tuple, path, input_names, output_names, **kwargs) -> None:
    """``torch.onnx.export`` with the legacy TorchScript exporter at opset 17, pinned on purpose.

    torch (2.9+) deprecates it for the torch.export-based (dynamo) exporter, which cannot write
    below opset 18 (measured here, torch 2.13). Opset 17 is what the robots' stacks parse: TensorRT
    8.5 on JetPack 5 (whose onnxruntime-gpu stops at 1.18) and XFeat's instance norm exports at 17.
    Every graph is checked for parity against torch after export (a failed check writes nothing),
    so moving to the dynamo exporter is a change of this one function once JetPack 5 is dropped.
    torch's deprecation warnings for it are silenced here, and only here."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.onnx.*")
        warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*", category=DeprecationWarning)
        torch.onnx.export(
            module, args, str(path), opset_version=OPSET, dynamo=False, input_names=input_names, output_names=output_names, **kwargs
        )


INPUT_NAME = "image"
OUTPUT_NAME = "descriptor"
METADATA_FORMAT = "hierloc-global-descriptor-1"
PARITY_TOLERANCE = 1e-4


def provider_hints(tensorrt_fp16: bool = True, cache: str = "~/.cache/hierloc/tensorrt", workspace_mb: int = 1024) -> dict:
    return {
        "order": ["tensorrt", "cuda", "cpu"],
        "tensorrt": {"fp16": tensorrt_fp16, "engine_cache_path": cache, "workspace_mb": workspace_mb},
        "cuda": {},
        "cpu": {"fallback": True, "note": "fp32; the *_int8 variant (dynamic int8 MatMul/Gemm) is CPU only"},
    }


def _set_metadata(model: onnx.ModelProto, metadata: dict[str, str]) -> None:
    keep = [p for p in model.metadata_props if p.key not in metadata]
    del model.metadata_props[:]
    model.metadata_props.extend(keep)
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value


def _atomic_save(model: onnx.ModelProto, path: Path) -> None:
    write_bytes_atomic(path, model.SerializeToString())


def sha256(path: str | Path) -> str:
    return sha256_file(path)


def save_if_parity(model: onnx.ModelProto, out: Path, check) -> dict:
    """Write ``model`` to ``out`` only if ``check(candidate_path)`` reports ``parity_ok``.

    The graph is saved beside ``out`` under a hidden candidate name and checked there, so a graph
    that fails parity never replaces a good one (e.g. a shipped model in ``models/``); the
    candidate is removed and the report says ``written: false``.
    """
    candidate = out.with_name(f".{out.name}.candidate")
    _atomic_save(model, candidate)
    try:
        report = dict(check(candidate))
        if report["parity_ok"]:
            os.replace(candidate, out)
    finally:
        candidate.unlink(missing_ok=True)
    report["written"] = bool(report["parity_ok"])
    if report["written"]:
        report.update({"path": str(out), "bytes": out.stat().st_size, "sha256": sha256(out)})
    return report


def weights_digest(model: onnx.ModelProto) -> str:
    digest = hashlib.sha256()
    for tensor in sorted(model.graph.initializer, key=lambda t: t.name):
        digest.update(tensor.name.encode())
        digest.update(onnx.numpy_helper.to_array(tensor).tobytes())
    return digest.hexdigest()


def read_retrieval_graph(path: str | Path, what: str = "MODEL", quantized: bool = True) -> onnx.ModelProto:
    """The retrieval graph at ``path`` (``hierloc-export onnx``/``baseline``/``resize``/``quantize``), with
    one-line errors naming the file and ``what`` it was given as: missing, not ONNX, not a hierloc
    retrieval graph, or (``quantized=False``) already quantized."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} not found")
    try:
        model = onnx.load(str(path))
    except Exception as error:  # protobuf's DecodeError and friends: not a ValueError, and no file name
        raise ValueError(f"{path}: {what} is not an ONNX model ({type(error).__name__}: {error})") from None
    metadata = {p.key: p.value for p in model.metadata_props}
    if metadata.get("hierloc.format") != METADATA_FORMAT:
        raise ValueError(f"{path}: {what} is not a hierloc retrieval graph (hierloc.format {metadata.get('hierloc.format')!r})")
    if not quantized and "hierloc.quantization" in metadata:
        raise ValueError(f"{path}: {what} is already quantized ({metadata['hierloc.quantization'][:80]}); quantize the fp32 graph")
    return model


def export_onnx(module: torch.nn.Module, out: str | Path, name: str, extra_metadata: dict | None = None) -> dict:
    """Export ``module`` at 1x1x480x640, check it, store the metadata; returns a parity report."""
    out = Path(out)
    module = module.eval()
    dummy = torch.zeros(1, 1, INPUT_HEIGHT, INPUT_WIDTH)
    with torch.no_grad():
        dim = int(module(dummy).shape[1])
    temp = out.with_name(f".{out.name}.export")
    out.parent.mkdir(parents=True, exist_ok=True)
    export_graph(module, (dummy,), temp, [INPUT_NAME], [OUTPUT_NAME], do_constant_folding=True)
    model = onnx.load(str(temp))
    temp.unlink()
    onnx.checker.check_model(model, full_check=True)
    metadata = {
        # what a map's descriptors are comparable with: the weights, not the file (the int8
        # variant keeps it, since it approximates the same descriptors)
        "hierloc.descriptor_space": f"{name}:{weights_digest(model)[:16]}",
        "hierloc.format": METADATA_FORMAT,
        "hierloc.name": name,
        "hierloc.descriptor_dim": str(dim),
        "hierloc.input": json.dumps({"name": INPUT_NAME, "shape": [1, 1, INPUT_HEIGHT, INPUT_WIDTH], "dtype": "float32"}),
        "hierloc.output": json.dumps({"name": OUTPUT_NAME, "shape": [1, dim], "dtype": "float32", "l2_normalised": True}),
        "hierloc.preprocessing": PREPROCESSING,
        "hierloc.providers": json.dumps(provider_hints()),
        "hierloc.architecture": json.dumps({"class": type(module).__name__, **module.config.to_dict()}),
        **(extra_metadata or {}),
    }
    _set_metadata(model, metadata)
    model.doc_string = f"hierloc retrieval network {name}: {PREPROCESSING}"
    report = save_if_parity(model, out, lambda candidate: parity(module, candidate))
    report.update({"descriptor_dim": dim, "opset": OPSET})
    return report


def parity(module: torch.nn.Module, onnx_path: str | Path, seed: int = 0) -> dict:
    """Max abs difference between torch and onnxruntime (CPU) on a random and a smooth image."""
    import onnxruntime as ort

    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (1, 1, INPUT_HEIGHT, INPUT_WIDTH)).astype(np.float32)
    ys, xs = np.mgrid[0:INPUT_HEIGHT, 0:INPUT_WIDTH]
    smooth = (127.5 + 100 * np.sin(xs / 37.0) * np.cos(ys / 23.0)).astype(np.float32)[None, None]
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    worst = 0.0
    for image in (noise, smooth):
        with torch.no_grad():
            expected = module.eval()(torch.from_numpy(image)).numpy()
        got = session.run([OUTPUT_NAME], {INPUT_NAME: image})[0]
        worst = max(worst, float(np.abs(expected - got).max()))
    return {"max_abs_diff": worst, "parity_ok": worst < PARITY_TOLERANCE}


def quantize_int8(fp32_path: str | Path, out: str | Path) -> dict:
    """Dynamic int8 of the MatMul/Gemm weights only (convolutions stay fp32), metadata kept."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    fp32_path, out = Path(fp32_path), Path(out)
    source = read_retrieval_graph(fp32_path, quantized=False)
    temp = out.with_name(f".{out.name}.quant")
    out.parent.mkdir(parents=True, exist_ok=True)
    quantize_dynamic(str(fp32_path), str(temp), op_types_to_quantize=["MatMul", "Gemm"], weight_type=QuantType.QInt8)
    model = onnx.load(str(temp))
    temp.unlink()
    metadata = {p.key: p.value for p in source.metadata_props}
    metadata["hierloc.name"] = metadata.get("hierloc.name", fp32_path.stem) + "_int8"
    metadata["hierloc.quantization"] = "dynamic int8 (onnxruntime quantize_dynamic), MatMul/Gemm weights only"
    hints = json.loads(metadata.get("hierloc.providers", "{}") or "{}")
    hints["order"] = ["cpu"]
    metadata["hierloc.providers"] = json.dumps(hints)
    _set_metadata(model, metadata)
    onnx.checker.check_model(model)
    _atomic_save(model, out)
    return {"path": str(out), "bytes": out.stat().st_size, "sha256": sha256(out)}


# The convolutions of the first encoder blocks stay fp32 in the static variant: measured on the
# trained width-1.0 student, int8 there wrecks the descriptors of smooth, low-contrast images
# (Nordland summer frames held out from calibration: mean cosine to fp32 0.14 with every block
# int8, 0.25 with blocks 0-1 fp32, 0.89 with blocks 0-2, 0.91 with blocks 0-3; models/README.md),
# while they cost little of the time. Even so, recall dropped (R@10 18.6 vs 22.4 %): not shipped.
# NetVLAD, the projection and the final L2 stay fp32 too: the soft assignment
# (alpha ~30) and the intra-normalisation amplify quantisation error.
STATIC_FP32_BLOCKS = 4


def check_fp32_blocks(model: onnx.ModelProto, fp32_blocks: int, path) -> None:
    """``fp32_blocks`` leaves at least the graph's last encoder block to quantize (more would
    quantize nothing and still be labelled static int8)."""
    blocks = {int(m[1]) for n in model.graph.node if (m := re.match(r"/features/features\.(\d+)/", n.name))}
    if not blocks:
        raise ValueError(f"{path}: no /features/features.N/ encoder blocks: not a MobileNetV2 export, nothing for --static to quantize")
    if not 0 <= fp32_blocks <= max(blocks):
        raise ValueError(f"--fp32-blocks {fp32_blocks}: {path} has encoder blocks 0-{max(blocks)}; keep 0 to {max(blocks)} of them fp32")


def _static_excluded_nodes(model: onnx.ModelProto, fp32_blocks: int) -> list[str]:
    early = tuple(f"/features/features.{b}/" for b in range(fp32_blocks))
    return [n.name for n in model.graph.node if not n.name.startswith("/features/") or n.name.startswith(early)]


#: activation calibration of the static int8 graph (onnxruntime's MinMax calibrater): ``minmax`` takes each
#: tensor's range over every calibration image, ``average`` the mean of the images' ranges (its moving-average
#: option; a few bright, high-contrast images then no longer set the step of every image's activations)
CALIBRATION_METHODS = ("minmax", "average")


def quantize_static_int8(
    fp32_path: str | Path,
    out: str | Path,
    calibration_images: list[str | Path],
    fp32_blocks: int = STATIC_FP32_BLOCKS,
    calibrate_method: str = "minmax",
) -> dict:
    """Static int8 (QDQ; weights int8 per channel, activations uint8, ``calibrate_method`` calibration) of the
    encoder's convolutions from block ``fp32_blocks`` on, calibrated on ``calibration_images``
    (training images, never evaluation queries). CPU only: TensorRT takes the fp32 graph."""
    import tempfile

    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from hierloc.images import read_image

    fp32_path, out = Path(fp32_path), Path(out)
    if not calibration_images:
        raise ValueError("static int8 needs calibration images (--calibration DIR...)")
    if calibrate_method not in CALIBRATION_METHODS:
        raise ValueError(f"--calibrate-method {calibrate_method!r}: one of {', '.join(CALIBRATION_METHODS)}")
    source = read_retrieval_graph(fp32_path, quantized=False)
    check_fp32_blocks(source, fp32_blocks, fp32_path)

    height, width = graph_input_size(source, fp32_path)  # a resized graph is calibrated at its own size

    class Reader(CalibrationDataReader):
        def __init__(self):
            self._paths = iter(calibration_images)

        def get_next(self):
            path = next(self._paths, None)
            return None if path is None else {INPUT_NAME: to_input(read_image(path), height, width)[None, None]}

    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as temp:
        prepared = Path(temp) / "prepared.onnx"
        quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
        quantized = Path(temp) / "static.onnx"
        quantize_static(
            str(prepared),
            str(quantized),
            Reader(),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["Conv", "Clip", "Add"],
            nodes_to_exclude=_static_excluded_nodes(onnx.load(str(prepared)), fp32_blocks),
            calibrate_method=CalibrationMethod.MinMax,
            # (onnxruntime's histogram methods, percentile and entropy, ran out of 23 GiB at this input here)
            extra_options={"CalibMovingAverage": True} if calibrate_method == "average" else {},
        )
        model = onnx.load(str(quantized))
    metadata = {p.key: p.value for p in source.metadata_props}
    metadata["hierloc.name"] = metadata.get("hierloc.name", fp32_path.stem) + "_static_int8"
    metadata["hierloc.quantization"] = json.dumps(
        {
            "kind": f"static int8 (onnxruntime quantize_static, QDQ, per-channel int8 weights, uint8 activations, {calibrate_method})",
            "quantized": f"encoder Conv/Clip/Add from block {fp32_blocks} on",
            "fp32": f"encoder blocks 0-{fp32_blocks - 1}, NetVLAD, projection",
            "calibration_images": len(calibration_images),
            "calibration_input": [height, width],
        }
    )
    hints = json.loads(metadata.get("hierloc.providers", "{}") or "{}")
    hints["order"] = ["cpu"]
    hints["cpu"] = {"fallback": True, "note": "static int8 QDQ for x86/ARM CPUs; TensorRT/CUDA: use the fp32 model"}
    metadata["hierloc.providers"] = json.dumps(hints)
    _set_metadata(model, metadata)
    onnx.checker.check_model(model)
    _atomic_save(model, out)
    return {
        "path": str(out),
        "bytes": out.stat().st_size,
        "sha256": sha256(out),
        "fp32_blocks": fp32_blocks,
        "calibrate_method": calibrate_method,
        "calibration_images": len(calibration_images),
    }


def graph_input_size(model: onnx.ModelProto, path) -> tuple[int, int]:
    """(height, width) of a retrieval graph's static 1x1xHxW input."""
    dims = [d.dim_value if d.HasField("dim_value") else None for d in model.graph.input[0].type.tensor_type.shape.dim]
    if len(dims) != 4 or dims[:2] != [1, 1] or not all(dims[2:]):
        raise ValueError(f"{path}: input is {dims}, expected a static 1x1xHxW image")
    return int(dims[2]), int(dims[3])


# The encoder's stride: below it the last layer has no spatial extent to pool. Other sizes need no
# multiple of it: a stride-2 layer of an odd size rounds up (240x320 -> 8x10 at the 320-channel layer).
INPUT_STRIDE = 32


def resize_input(source_path: str | Path, out: str | Path, height: int, width: int) -> dict:
    """The fp32 retrieval graph with a different static input size (``height`` x ``width``, at least
    32), for a CPU where the 480x640 network dominates the frame (issue 31).

    Same weights: the encoder is convolutional and NetVLAD pools over all positions; the export's
    reshapes are ``(N, C, -1)`` from the tensor's own shape, so only the input dims change and ONNX
    shape inference (strict) must carry the new size through every node. A graph where the size was
    folded into a constant (onnxruntime's quantization pre-processing folds ``/netvlad/Expand``'s
    shape to 1x320x15x20) is refused: resize the fp32 graph and quantize that.

    The descriptors are not those of the 480x640 graph (the network sees the scene at another scale),
    so the graph gets its own ``hierloc.descriptor_space`` (the source's + ``@HxW``) and a map built
    with one size is refused by the other (``hierloc.localize.retrieval.check_map_fits_model``)."""
    from onnx import shape_inference

    source_path, out = Path(source_path), Path(out)
    if height < INPUT_STRIDE or width < INPUT_STRIDE:
        raise ValueError(f"--size {height}x{width}: height and width must be at least {INPUT_STRIDE}")
    model = read_retrieval_graph(source_path)
    metadata = {p.key: p.value for p in model.metadata_props}
    if "hierloc.quantization" in metadata:
        raise ValueError(f"{source_path}: a quantized graph (its shapes are folded at its size); resize the fp32 graph and quantize it")
    old_height, old_width = graph_input_size(model, source_path)
    if (height, width) == (old_height, old_width):
        raise ValueError(f"{source_path}: the graph's input is already {height}x{width}")
    dims = model.graph.input[0].type.tensor_type.shape.dim
    dims[2].dim_value, dims[3].dim_value = height, width
    del model.graph.value_info[:]
    try:
        model = shape_inference.infer_shapes(model, check_type=True, strict_mode=True)
    except Exception as error:  # onnx's InferenceError names the node that kept the old size
        raise ValueError(f"{source_path}: the graph does not run at {height}x{width}: {error}") from None
    output = [d.dim_value for d in model.graph.output[0].type.tensor_type.shape.dim]
    dim = int(metadata["hierloc.descriptor_dim"])
    if output != [1, dim]:
        raise ValueError(f"{source_path}: at {height}x{width} the output is {output}, expected [1, {dim}]")
    base = metadata.get("hierloc.name", source_path.stem).removesuffix(f"_{old_height}x{old_width}")
    space = metadata.get("hierloc.descriptor_space", "").split("@")[0]
    metadata.update(
        {
            "hierloc.name": f"{base}_{height}x{width}",
            "hierloc.descriptor_space": f"{space}@{height}x{width}",
            "hierloc.input": json.dumps({"name": INPUT_NAME, "shape": [1, 1, height, width], "dtype": "float32"}),
            "hierloc.preprocessing": PREPROCESSING.replace("640x480", f"{width}x{height}").replace("1x1x480x640", f"1x1x{height}x{width}"),
            "hierloc.resized_from": json.dumps({"file": source_path.name, "sha256": sha256(source_path), "input": [old_height, old_width]}),
        }
    )
    _set_metadata(model, metadata)
    model.doc_string = f"hierloc retrieval network {metadata['hierloc.name']}: {metadata['hierloc.preprocessing']}"
    onnx.checker.check_model(model, full_check=True)
    _atomic_save(model, out)
    return {"path": str(out), "bytes": out.stat().st_size, "sha256": sha256(out), "input": [1, 1, height, width]}
