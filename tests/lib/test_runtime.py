"""The inference runtimes (ONNX Runtime, bfloat16): the output of eager PyTorch, built once per
model and weights, the choice ``auto`` makes, and the errors of a runtime that cannot run."""

import numpy as np
import pytest
import torch

from kneenav_pipeline.lib.segmentation.model import UNet11
from kneenav_pipeline.lib.segmentation.predict import predict_probabilities
from kneenav_pipeline.lib.segmentation.runtime import (Bf16Model, OnnxModel, cpu_has_native_bf16, inference_model,
                                                       resolve_runtime)


def test_onnx_runtime_gives_eager_pytorchs_probabilities():
    torch.manual_seed(0)
    model = UNet11(num_filters=16).eval()
    x = torch.randn(3, 3, 64, 96)
    with torch.inference_mode():
        ref = model.probabilities(model(x))
    ort_model = OnnxModel(model, (64, 96))
    prob = ort_model.probabilities(ort_model(x))
    assert prob.shape == ref.shape and float((prob - ref).abs().max()) < 1e-4
    assert float((prob.argmax(1) == ref.argmax(1)).float().mean()) >= 0.999
    images = [np.random.default_rng(k).integers(0, 255, (120, 160, 3), np.uint8) for k in range(2)]
    eager = predict_probabilities(model, images, (64, 96), runtime="eager")
    onnx = predict_probabilities(model, images, (64, 96), runtime="onnxruntime")
    assert all(np.abs(a - b).max() < 1e-4 for a, b in zip(eager, onnx))


def test_bf16_stays_within_bfloat16s_rounding_of_eager():
    torch.manual_seed(0)
    model = UNet11(num_filters=16).eval()
    x = torch.randn(2, 3, 64, 96)
    with torch.inference_mode():
        ref = model.probabilities(model(x))
    bf = Bf16Model(model)
    prob = bf.probabilities(bf(x))
    assert prob.dtype == torch.float32 and prob.shape == ref.shape
    # 8 mantissa bits through 11 conv layers: probabilities within a few 1e-2, classes nearly all equal
    assert float((prob - ref).abs().max()) < 0.05
    assert float((prob.argmax(1) == ref.argmax(1)).float().mean()) >= 0.99
    assert next(model.parameters()).dtype == torch.float32      # the model itself is left in float32


def test_auto_picks_bf16_only_on_native_bfloat16_then_onnx_runtime():
    assert cpu_has_native_bf16("flags\t\t: fpu avx2 avx512f avx512_bf16 amx_tile\n")
    assert cpu_has_native_bf16("flags\t\t: fpu avx2 amx_bf16\n")
    assert not cpu_has_native_bf16("flags\t\t: fpu sse avx2 avx512f avx512_vnni\n")
    assert resolve_runtime("auto", on_cpu=True, native_bf16=True) == "bf16"
    assert resolve_runtime("auto", on_cpu=True, native_bf16=False) == "onnxruntime"
    assert resolve_runtime("auto", on_cpu=False, native_bf16=True) == "eager"
    assert resolve_runtime("onnxruntime", on_cpu=True, native_bf16=True) == "onnxruntime"


def test_the_wrappers_are_kept_per_model_and_weights():
    model = UNet11(num_filters=16).eval()
    first = inference_model(model, (64, 64), "onnxruntime")
    assert isinstance(first, OnnxModel) and inference_model(model, (64, 64), "onnxruntime") is first
    assert inference_model(model, (64, 64), "eager") is model
    assert isinstance(inference_model(model, (64, 64), "auto"), Bf16Model if cpu_has_native_bf16() else OnnxModel)
    bf = inference_model(model, (64, 64), "bf16")
    assert isinstance(bf, Bf16Model) and inference_model(model, (64, 64), "bf16") is bf
    with torch.no_grad():
        next(model.parameters()).add_(1.0)          # weights changed in place: wrapped again
    assert inference_model(model, (64, 64), "bf16") is not bf
    with pytest.raises(ValueError, match="expected one of"):
        inference_model(model, (64, 64), "tensorrt")
