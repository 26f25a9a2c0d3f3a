"""The ONNX Runtime inference path: the same output as eager PyTorch, built once per model and
weights, and the errors of a runtime that cannot run."""

import numpy as np
import pytest
import torch

from kneenav_pipeline.lib.segmentation.model import UNet11
from kneenav_pipeline.lib.segmentation.predict import predict_probabilities
from kneenav_pipeline.lib.segmentation.runtime import OnnxModel, inference_model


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


def test_the_export_is_kept_per_model_and_weights():
    model = UNet11(num_filters=16).eval()
    first = inference_model(model, (64, 64), "auto")
    assert isinstance(first, OnnxModel) and inference_model(model, (64, 64), "auto") is first
    assert inference_model(model, (64, 64), "eager") is model
    with torch.no_grad():
        next(model.parameters()).add_(1.0)          # weights changed in place: exported again
    assert inference_model(model, (64, 64), "auto") is not first
    with pytest.raises(ValueError, match="expected one of"):
        inference_model(model, (64, 64), "tensorrt")
