"""Segmentation library: the network, weight loading, metrics on hand-made masks, training that
learns, deterministic seeds, checkpoints, labels (PNG and COCO), folds and frame picking."""

import json

import numpy as np
import pytest
import torch

from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.lib.segmentation.labels import read_coco, read_manual_labels
from kneenav_pipeline.lib.segmentation.metrics import iou_dice
from kneenav_pipeline.lib.segmentation.model import UNet11, load_vgg11_weights, vgg11_features
from kneenav_pipeline.lib.segmentation.search import loso_folds, sample_configs, split_for_propagation
from kneenav_pipeline.lib.segmentation.config import Sample, TrainConfig
from kneenav_pipeline.lib.segmentation.predict import predict
from kneenav_pipeline.lib.segmentation.train import load_checkpoint, save_checkpoint, train_model, training_precision


@pytest.mark.parametrize("filters", [16, 32])
def test_unet11_shapes_for_both_decoder_widths(filters):
    m = UNet11(num_classes=3, num_filters=filters, dropout=0.5)
    assert m(torch.zeros(2, 3, 64, 96)).shape == (2, 3, 64, 96)
    with pytest.raises(ValueError, match="multiples of 32"):
        m(torch.zeros(1, 3, 60, 96))


def test_frozen_encoder_and_sigmoid_head():
    m = UNet11(num_classes=4, freeze_encoder=True, head="sigmoid")
    assert not any(p.requires_grad for p in m.encoder.parameters())
    assert all(p.requires_grad for p in m.final.parameters())
    with torch.no_grad():
        p = m.probabilities(m(torch.zeros(1, 3, 32, 32)))
    assert p.shape == (1, 4, 32, 32) and float(p.min()) >= 0 and float(p.max()) <= 1


def test_loads_a_torchvision_format_vgg11_state_dict(tmp_path):
    torch.manual_seed(1)
    donor = vgg11_features()
    state = {f"features.{k}": v.clone() for k, v in donor.state_dict().items()}
    state["classifier.0.weight"] = torch.zeros(4096, 25088)[:2]       # present in real files, ignored
    path = tmp_path / "vgg11.pth"
    torch.save(state, path)
    m = UNet11(num_filters=16)
    assert load_vgg11_weights(m, path) == 16
    assert torch.equal(m.encoder[0].weight, donor[0].weight) and torch.equal(m.conv5[2].bias, donor[18].bias)
    torch.save({"features.0.weight": torch.zeros(3)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a torchvision vgg11 state dict"):
        load_vgg11_weights(m, tmp_path / "bad.pth")
    (tmp_path / "junk.pth").write_text("not torch")
    with pytest.raises(ValueError, match="cannot be read by torch.load"):
        load_vgg11_weights(m, tmp_path / "junk.pth")


def test_iou_and_dice_on_hand_made_masks():
    label = np.zeros((10, 10), np.uint8)
    label[0:4, 0:5] = 1          # femur: 20 px
    pred = np.zeros_like(label)
    pred[0:4, 0:4] = 1           # 16 px inside the femur
    pred[9, 9] = 2               # tibia predicted, absent from the label
    s = iou_dice(pred, label)
    assert s[1] == pytest.approx((16 / 20, 32 / 36))
    assert s[2] == (0.0, 0.0)                      # absent but predicted -> 0
    s = iou_dice(np.zeros_like(label), np.zeros_like(label))
    assert np.isnan(s[1][0]) and np.isnan(s[2][1])  # absent and not predicted -> NaN (excluded)
    with pytest.raises(ValueError):
        iou_dice(pred, label[:5])


def _toy_samples(tmp_path, n=4, size=(64, 96)):
    """Frames of a bright disc (femur) and a square (tibia) on noise, with exact labels."""
    import cv2

    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        img = rng.integers(0, 60, size=(*size, 3), dtype=np.uint8)
        lab = np.zeros(size, np.uint8)
        cx = 20 + 10 * i
        cv2.circle(lab, (cx, 22), 12, 1, -1)
        lab[40:58, 50 + 5 * i:70 + 5 * i] = 2
        img[lab == 1] = (230, 220, 200)
        img[lab == 2] = (200, 120, 90)
        cv2.imwrite(str(tmp_path / f"{i}.png"), img[..., ::-1])
        cv2.imwrite(str(tmp_path / f"{i}_l.png"), lab)
        out.append(Sample(tmp_path / f"{i}.png", tmp_path / f"{i}_l.png", str(i)))
    return out


def test_training_lowers_the_loss_and_is_deterministic(tmp_path):
    samples = _toy_samples(tmp_path)
    cfg = TrainConfig(epochs=12, learning_rate=1e-3, input_size=(64, 96), batch_size=4, seed=3, augment=False)
    a = train_model(samples, cfg, log=lambda m: None)
    losses = [h["loss"] for h in a.history]
    assert losses[-1] < 0.7 * losses[0]
    b = train_model(samples, cfg, log=lambda m: None)
    assert [h["loss"] for h in b.history] == pytest.approx(losses, rel=1e-5)
    # a checkpoint gives back the same predictions
    folder = save_checkpoint(tmp_path / "models" / "v1", a.model, cfg, metrics={"loss": losses[-1]},
                             data_fingerprint="abc")
    model, cfg2, meta = load_checkpoint(folder, "cpu")
    import cv2

    img = cv2.imread(str(samples[0].image))[..., ::-1].copy()
    assert cfg2 == cfg and meta["data_fingerprint"] == "abc" and len(meta["code_version"]) == 12
    assert np.array_equal(predict(model, [img], cfg.input_size)[0], predict(a.model, [img], cfg.input_size)[0])


def test_frozen_blocks_keep_their_weights_and_the_rest_trains(tmp_path):
    """``frozen_blocks``: encoder blocks conv1 ... conv<k> leave training as they came (no
    gradient, not in the optimizer); the later blocks and the decoder learn."""
    samples = _toy_samples(tmp_path)
    cfg = TrainConfig(epochs=2, learning_rate=1e-3, input_size=(64, 96), batch_size=4, seed=3, augment=False,
                      frozen_blocks=3, precision="fp32")
    torch.manual_seed(cfg.seed)
    start = UNet11(num_classes=3, num_filters=cfg.decoder_filters)     # the weights train_model starts from
    trained = train_model(samples, cfg, log=lambda m: None).model
    for name in ("conv1", "conv2", "conv3"):
        for a, b in zip(getattr(start, name).parameters(), getattr(trained, name).parameters()):
            assert torch.equal(a, b) and not b.requires_grad
    for name in ("conv4", "dec1", "final"):
        assert any(not torch.equal(a, b) for a, b in zip(getattr(start, name).parameters(),
                                                          getattr(trained, name).parameters()))
    with pytest.raises(InputError, match="frozen_blocks"):
        TrainConfig(frozen_blocks=6)


def test_bf16_mixed_precision_training_learns_like_fp32(tmp_path):
    samples = _toy_samples(tmp_path)
    logs = {}
    runs = {}
    for precision in ("fp32", "bf16"):
        cfg = TrainConfig(epochs=12, learning_rate=1e-3, input_size=(64, 96), batch_size=4, seed=3, augment=False,
                          precision=precision)
        logs[precision] = []
        runs[precision] = train_model(samples, cfg, log=logs[precision].append)
    assert "training in bf16" in logs["bf16"] and "training in fp32" in logs["fp32"]
    fp32, bf16 = ([h["loss"] for h in runs[k].history] for k in ("fp32", "bf16"))
    assert bf16[-1] < 0.7 * bf16[0]
    assert bf16[-1] == pytest.approx(fp32[-1], rel=0.15)       # bfloat16 rounding, not another training
    p = next(runs["bf16"].model.parameters())
    assert p.dtype == torch.float32 and p.is_contiguous()         # float32 weights, the usual layout
    assert training_precision("auto", "cpu", native_bf16=True) == "bf16"
    assert training_precision("auto", "cpu", native_bf16=False) == "fp32"
    assert training_precision("auto", "cuda", native_bf16=True) == "fp32"
    assert training_precision("bf16", "cpu", native_bf16=False) == "bf16"
    with pytest.raises(InputError, match="precision"):
        TrainConfig(precision="fp16")


def test_augmentation_moves_image_and_label_together(tmp_path):
    from kneenav_pipeline.lib.segmentation.model import IMAGENET_MEAN, IMAGENET_STD
    from kneenav_pipeline.lib.segmentation.dataset import TrainingDataset

    samples = _toy_samples(tmp_path, n=2)
    cfg = TrainConfig(epochs=1, input_size=(64, 96), batch_size=2, augment=True, freeze_encoder=True, dropout=0.3)
    plain = TrainingDataset(samples, TrainConfig(input_size=(64, 96), augment=False), augment=False)
    x0, y0 = plain[0]
    ds = TrainingDataset(samples, cfg, augment=True)
    moved = 0
    for _ in range(8):
        x, y = ds[0]
        red = (x[0].numpy() * IMAGENET_STD[0] + IMAGENET_MEAN[0]) * 255.0
        bright, bone = red > 150, y.numpy() > 0
        # the bright shapes are the bones after every flip, shift, turn and brightness change
        assert (bright == bone).mean() > 0.97
        moved += int(not np.array_equal(y.numpy(), y0.numpy()))
    assert moved >= 4                     # augmentation draws differ from the plain sample
    res = train_model(samples, cfg, log=lambda m: None)
    assert np.isfinite(res.history[0]["loss"])


def test_the_dataset_decodes_each_sample_once_and_gives_the_same_samples(tmp_path, monkeypatch):
    """The decoded images are kept (read-only) across epochs: the same tensors as decoding every
    time, one read per file; past the cache's budget, every call decodes again."""
    import kneenav_pipeline.lib.segmentation.dataset as dataset

    samples = _toy_samples(tmp_path, n=3)
    cfg = TrainConfig(input_size=(64, 96), augment=True, roi_share=0.5)
    reads = []
    real = dataset.read_rgb
    monkeypatch.setattr(dataset, "read_rgb", lambda path: reads.append(path) or real(path))
    kept, fresh = dataset.TrainingDataset(samples, cfg, augment=True), \
        dataset.TrainingDataset(samples, cfg, augment=True, cache_mb=0)
    for _epoch in range(3):
        for i in range(len(samples)):
            (xa, ya), (xb, yb) = kept[i], fresh[i]
            assert np.array_equal(xa.numpy(), xb.numpy()) and np.array_equal(ya.numpy(), yb.numpy())
    assert len(reads) == 3 + 3 * 3                   # the kept dataset read each file once
    assert len(kept.decoded) == 3 and not fresh.decoded and fresh.held_bytes == 0
    rgb, label = kept.decode(0)
    assert not rgb.flags.writeable and not label.flags.writeable
    assert kept.held_bytes == sum(a.nbytes + b.nbytes for a, b in kept.decoded.values())


def test_manual_labels_from_png_and_coco(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "000004.png"), np.full((8, 10), 1, np.uint8))
    coco = {"images": [{"id": 7, "file_name": "frames/s01/000031.png", "width": 10, "height": 8}],
            "categories": [{"id": 1, "name": "Femur"}, {"id": 2, "name": "tibia"}],
            "annotations": [{"id": 1, "image_id": 7, "category_id": 2,
                             "segmentation": [[2, 2, 6, 2, 6, 5, 2, 5]]}]}
    (tmp_path / "labels.json").write_text(json.dumps(coco))
    labels = read_manual_labels(tmp_path)
    assert sorted(labels) == [4, 31]
    m = labels[31]
    assert m.shape == (8, 10) and m[3, 4] == 2 and m[0, 0] == 0 and (m == 2).sum() == 5 * 4
    coco["categories"][0]["name"] = "patella"
    (tmp_path / "labels.json").write_text(json.dumps(coco))
    with pytest.raises(InputError, match="unknown categories"):
        read_coco(tmp_path / "labels.json")


def test_leave_one_subject_out_never_splits_a_subject():
    subject_of = {"s01": "a", "s02": "a", "s03": "b", "s04": "c"}
    folds = loso_folds(subject_of)
    assert [f[0] for f in folds] == ["a", "b", "c"]
    for held, train, val in folds:
        assert {subject_of[s] for s in val} == {held} and held not in {subject_of[s] for s in train}
    with pytest.raises(InputError, match="at least 2 training subjects"):
        loso_folds({"s01": "a"})


def test_search_configs_come_from_the_space():
    space = {"epochs": [2, 4], "learning_rate": [1e-5, 1e-3], "dropout": [0.0, 0.7], "freeze_encoder": [True],
             "decoder_filters": [16, 32], "input_size": [[64, 96]]}
    cfgs = sample_configs(space, 20, 0, {"batch_size": 2})
    assert all(c.epochs in (2, 4) and 1e-5 <= c.learning_rate <= 1e-3 and 0 <= c.dropout <= 0.7 for c in cfgs)
    assert {c.decoder_filters for c in cfgs} == {16, 32} and all(c.freeze_encoder for c in cfgs)
    assert sample_configs(space, 5, 0, {}) == sample_configs(space, 5, 0, {})


def test_propagation_frames_are_spread_and_held_out_frames_disjoint():
    train, held = split_for_propagation(list(range(0, 200, 2)), 10, 5)
    assert len(train) == 10 and not set(train) & set(held) and len(held) == 20
    assert train[0] == 0 and train[-1] == 198                       # spread over the whole session
    assert split_for_propagation([3], 100, 5) == ([3], [])


def test_a_session_without_manual_labels_is_skipped_not_failed(tmp_path):
    """A new recording arrives before anyone annotated it: empty labels with the reason, and the
    session is left out of training."""
    import pandas as pd
    import yaml

    from kneenav_pipeline.lib.layout import DataLayout
    from kneenav_pipeline.lib.manifest import training_sessions
    from kneenav_pipeline.lib.segmentation.stages import propagate_labels
    from tests.conftest import manifest_dict

    layout = DataLayout(tmp_path / "data").ensure()
    frames = pd.DataFrame({"frame_index": [0, 1], "color_frame_number": [1, 4]})
    inpainted = pd.DataFrame({"frame_index": [0, 1], "path": ["000000.jpg", "000001.jpg"]})
    table, summary = propagate_labels(layout, "s09", frames, inpainted, TrainConfig(), k=4, holdout_every=3)
    assert table.empty and {"frame_index", "label_path", "femur_px"} <= set(table.columns)
    assert summary["manual_labels"] == 0 and "no manual labels" in summary["skipped"]
    layout.manifest_path("s09").write_text(yaml.safe_dump(manifest_dict("s09")))
    layout.table_path("propagated_labels", "s09").parent.mkdir(parents=True, exist_ok=True)
    table.to_parquet(layout.table_path("propagated_labels", "s09"))
    assert training_sessions(layout, "propagated_labels") == {}


def test_class_mask_is_argmax_ties_to_the_first_class():
    from kneenav_pipeline.lib.segmentation.predict import class_mask

    p = np.array([[[0.5, 0.2, 0.3, 0.4]], [[0.5, 0.5, 0.3, 0.2]], [[0.0, 0.3, 0.4, 0.4]]], np.float32)
    # ties: 0 = 1 -> 0; 0 < 1 > 2 -> 1; 2 wins; 2 = 0 -> 0
    assert class_mask(p).tolist() == [[0, 1, 2, 0]]
    rng = np.random.default_rng(1)
    q = np.round(rng.random((3, 40, 50)), 1).astype(np.float32)     # many ties
    np.testing.assert_array_equal(class_mask(q), q.argmax(0))


def test_epochs_for_steps_by_hand():
    """10 samples in batches of 4: 3 steps an epoch (the short last batch is one)."""
    from kneenav_pipeline.lib.segmentation.train import epochs_for_steps

    assert epochs_for_steps(4, 10, 4) == 4                        # no rule: as asked
    assert epochs_for_steps(4, 10, 4, min_steps=30) == 10         # ceil(30 / 3)
    assert epochs_for_steps(60, 10, 4, max_steps=30) == 10        # floor(30 / 3)
    assert epochs_for_steps(60, 10, 4, max_steps=2) == 1          # at least one epoch
    assert epochs_for_steps(5, 10, 4, max_steps=300) == 5


def test_the_cosine_schedule_by_hand_and_in_a_training(tmp_path):
    """``lr_schedule``: constant keeps the rate; cosine starts at it, is half of it halfway and
    falls toward 0 (0.5 lr (1 + cos(pi k / n))); in a training the first step is the same, the
    later ones are not."""
    from dataclasses import replace

    from kneenav_pipeline.lib.segmentation.train import learning_rate_at

    const, cos = TrainConfig(learning_rate=1e-3), TrainConfig(learning_rate=1e-3, lr_schedule="cosine")
    assert [learning_rate_at(const, k, 10) for k in (0, 5, 9)] == [1e-3, 1e-3, 1e-3]
    assert learning_rate_at(cos, 0, 10) == pytest.approx(1e-3)
    assert learning_rate_at(cos, 5, 10) == pytest.approx(5e-4)
    assert learning_rate_at(cos, 9, 10) == pytest.approx(0.5e-3 * (1 + np.cos(0.9 * np.pi)))    # 2.45e-5
    with pytest.raises(InputError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")
    samples = _toy_samples(tmp_path)
    cfg = TrainConfig(epochs=4, learning_rate=1e-3, input_size=(64, 96), batch_size=4, seed=3, augment=False)
    flat = train_model(samples, cfg, log=lambda m: None)
    falling = train_model(samples, replace(cfg, lr_schedule="cosine"), log=lambda m: None)
    assert falling.history[0]["loss"] == pytest.approx(flat.history[0]["loss"], rel=1e-6)   # one step an epoch
    assert falling.history[-1]["loss"] != pytest.approx(flat.history[-1]["loss"], rel=1e-4)
