"""Inference runtimes for a trained network on the CPU: eager PyTorch, or ONNX Runtime.

``kneenav bench segmentation`` measures them side by side at equal output (the share of pixels
whose class differs from eager's). ONNX Runtime runs the network exported once per process and
input size (TorchScript-based ``torch.onnx.export``, opset 17, a dynamic batch axis) with its
graph optimizations; it is the default on the CPU (``auto``) where it is installed, eager PyTorch
on a GPU. The wrapper keeps the model's ``head`` and ``probabilities`` (applied in torch to the
logits ONNX Runtime returns), so that callers see a model.
"""

from __future__ import annotations

import io

import numpy as np

RUNTIMES = ("auto", "eager", "onnxruntime")


class OnnxModel:
    """``model`` (a UNet11 in eval mode) as ONNX Runtime runs it at ``input_size`` (H, W): called on
    an (N,3,H,W) float tensor it returns the (N,C,H,W) logits as a torch tensor. ``threads``: ONNX
    Runtime's intra-op threads (default: torch's)."""

    def __init__(self, model, input_size: tuple[int, int], threads: int | None = None):
        import onnxruntime as ort
        import torch

        self.model, self.input_size = model, tuple(input_size)
        self.head = getattr(model, "head", "softmax")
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

    def probabilities(self, logits):
        return self.model.probabilities(logits)

    def parameters(self):
        return self.model.parameters()

    def eval(self):
        return self


def inference_model(model, input_size: tuple[int, int], runtime: str = "auto"):
    """The model to run inference with: ``model`` itself (``eager``, or ``auto`` on a GPU or
    without onnxruntime) or its :class:`OnnxModel` (``onnxruntime``, or ``auto`` on the CPU),
    built once per model and input size and kept on the model."""
    if runtime not in RUNTIMES:
        raise ValueError(f"inference runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
    if runtime == "eager" or isinstance(model, OnnxModel):
        return model
    on_cpu = next(model.parameters()).device.type == "cpu"
    if runtime == "auto":
        try:
            import onnxruntime  # noqa: F401
        except ImportError:
            return model
        if not on_cpu:
            return model
    elif not on_cpu:
        raise ValueError("the onnxruntime runtime runs on the CPU; the model is on "
                         f"{next(model.parameters()).device}")
    # keyed by the weights' in-place update counters too: a model trained further is exported again
    key = (tuple(input_size), tuple(p._version for p in model.parameters()))
    cache = model.__dict__.setdefault("_kneenav_onnx", {})
    if key not in cache:
        cache.clear()
        cache[key] = OnnxModel(model, input_size)
    return cache[key]
