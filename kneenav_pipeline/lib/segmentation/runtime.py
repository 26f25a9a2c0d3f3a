"""Inference runtimes for a trained network on the CPU: eager PyTorch, ONNX Runtime, or bfloat16.

``kneenav bench segmentation-speed`` measures them side by side at equal output (the share of
pixels whose class differs from eager float32's, on a trained model and real frames where a data
root has them).

- ``onnxruntime``: the network exported once per process and input size (TorchScript-based
  ``torch.onnx.export``, opset 17, a dynamic batch axis), run with ONNX Runtime's graph
  optimizations.
- ``bf16``: a channels-last bfloat16 copy of the network in PyTorch, which oneDNN runs on the
  CPU's own bfloat16 units (AVX512-BF16, AMX). Without them bfloat16 is emulated and slower than
  float32, so ``auto`` takes it only where :func:`cpu_has_native_bf16`.
- ``auto``: ``bf16`` on a CPU with native bfloat16, else ONNX Runtime where it is installed, else
  eager; eager PyTorch on a GPU.

The wrappers keep the model's ``head`` and ``probabilities`` (applied in float32 to the logits),
so that callers see a model.
"""

from __future__ import annotations

import io

import numpy as np

RUNTIMES = ("auto", "eager", "onnxruntime", "bf16")


def cpu_has_native_bf16(cpuinfo: str | None = None) -> bool:
    """True when the CPU computes in bfloat16 itself (the ``avx512_bf16`` or ``amx_bf16`` flag of
    ``/proc/cpuinfo``; False where that file is absent)."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            return False
    flags = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[-1].split())
    return bool(flags & {"avx512_bf16", "amx_bf16"})


class WrappedModel:
    """What callers use of a network besides calling it: its ``head``, ``probabilities`` (applied
    in float32 to the logits) and ``parameters``; ``eval`` leaves it as it is."""

    def __init__(self, model):
        self.model = model
        self.head = getattr(model, "head", "softmax")

    def probabilities(self, logits):
        return self.model.probabilities(logits)

    def parameters(self):
        return self.model.parameters()

    def eval(self):
        return self


class Bf16Model(WrappedModel):
    """``model`` as a channels-last bfloat16 copy: called on an (N,3,H,W) float tensor it returns the
    (N,C,H,W) logits in float32. The copy is the model's weights rounded to bfloat16 (8 bits of
    mantissa): probabilities move by about 1e-2, and the class of a pixel changes only where two
    classes were within that of each other (measured in ``bench segmentation-speed``)."""

    def __init__(self, model):
        import copy

        import torch

        super().__init__(model)
        self.bf16 = copy.deepcopy(model).eval().to(memory_format=torch.channels_last).to(torch.bfloat16)

    def __call__(self, x):
        import torch

        with torch.inference_mode():
            return self.bf16(x.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)).float()



class OnnxModel(WrappedModel):
    """``model`` (a UNet11 in eval mode) as ONNX Runtime runs it at ``input_size`` (H, W): called on
    an (N,3,H,W) float tensor it returns the (N,C,H,W) logits as a torch tensor. ``threads``: ONNX
    Runtime's intra-op threads (default: torch's)."""

    def __init__(self, model, input_size: tuple[int, int], threads: int | None = None):
        import onnxruntime as ort
        import torch

        super().__init__(model)
        self.input_size = tuple(input_size)
        was_training = model.training
        model.eval()
        buf = io.BytesIO()
        with torch.no_grad():
            torch.onnx.export(model, (torch.zeros(1, 3, *self.input_size),), buf, dynamo=False, opset_version=17,
                              input_names=["image"], output_names=["logits"],
                              dynamic_axes={"image": {0: "batch"}, "logits": {0: "batch"}})
        model.train(was_training)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(buf.getvalue(), options, providers=["CPUExecutionProvider"])

    def __call__(self, x):
        import torch

        arr = np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)
        return torch.from_numpy(self.session.run(None, {"image": arr})[0])


def resolve_runtime(runtime: str, on_cpu: bool, native_bf16: bool | None = None) -> str:
    """The runtime ``auto`` stands for (module docstring); other names are checked and returned."""
    if runtime not in RUNTIMES:
        raise ValueError(f"inference runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
    if runtime != "auto":
        return runtime
    if not on_cpu:
        return "eager"
    if cpu_has_native_bf16() if native_bf16 is None else native_bf16:
        return "bf16"
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return "eager"
    return "onnxruntime"


def inference_model(model, input_size: tuple[int, int], runtime: str = "auto"):
    """The model to run inference with: ``model`` itself (``eager``), its :class:`OnnxModel`
    (``onnxruntime``) or its :class:`Bf16Model` (``bf16``); ``auto`` as :func:`resolve_runtime`
    picks. Wrappers are built once per model, weights and input size and kept on the model."""
    if isinstance(model, WrappedModel):
        return model
    on_cpu = next(model.parameters()).device.type == "cpu"
    runtime = resolve_runtime(runtime, on_cpu)
    if runtime == "eager":
        return model
    if not on_cpu:
        raise ValueError(f"the {runtime} runtime runs on the CPU; the model is on {next(model.parameters()).device}")
    # keyed by the weights' in-place update counters too: a model trained further is wrapped again
    key = (runtime, tuple(input_size), tuple(p._version for p in model.parameters()))
    cache = model.__dict__.setdefault("_kneenav_runtime", {})
    if key not in cache:
        cache.clear()
        cache[key] = OnnxModel(model, input_size) if runtime == "onnxruntime" else Bf16Model(model)
    return cache[key]
