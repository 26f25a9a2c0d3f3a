"""The knee region of interest: boxes by hand-computed values, jitter inside the frame, a boxed
result against the whole frame's, the two-pass prediction, the class-weighted loss."""

import numpy as np
import pytest
import torch

from kneenav_pipeline.lib.errors import InputError
from kneenav_pipeline.lib.segmentation.roi import (RoiParams, box_around, jitter_box, mask_box,
                                                   place_box, probability_box)
from kneenav_pipeline.lib.segmentation.config import TrainConfig
from kneenav_pipeline.lib.segmentation.predict import (FrameProbabilities, class_confidence, class_mask,
                                                      predict, predict_boxed, predict_probabilities,
                                                      probabilities_at_input)
from kneenav_pipeline.lib.segmentation.train import dice_ce_loss


def test_box_around_a_square_grows_by_the_margin_and_takes_the_input_aspect():
    ys, xs = np.mgrid[100:120, 200:220]           # a 20x20 px block
    # 400 pixels, 20 per row: the 1st and 99th percentiles are rows 100 and 119, extent 20 px;
    # margin 0.5 each side doubles it to 40 px high, and the 4:3 aspect makes it 53 px wide
    box = box_around(ys.ravel(), xs.ravel(), (360, 640), aspect_wh=4 / 3, margin=0.5, min_height_px=8)
    x0, y0, x1, y1 = box
    assert (y1 - y0, x1 - x0) == (40, 53)
    assert (x0 + x1) / 2 == pytest.approx(210, abs=1) and (y0 + y1) / 2 == pytest.approx(110, abs=1)


def test_place_box_shifts_inside_and_falls_back_to_the_whole_frame():
    assert place_box(5, 5, 40, (360, 640), 2.0) == (0, 0, 80, 40)               # corner: shifted in
    assert place_box(355, 635, 40, (360, 640), 2.0) == (560, 320, 640, 360)
    assert place_box(180, 320, 400, (360, 640), 4 / 3) == (0, 0, 640, 360)       # larger than the frame


def test_mask_box_needs_enough_bone_and_ignores_a_stray_pixel():
    m = np.zeros((360, 640), np.uint8)
    assert mask_box(m, 4 / 3, RoiParams()) is None
    m[150:190, 300:340] = 1
    m[10, 10] = 2                                   # one stray pixel far away: below the 1st percentile
    x0, y0, x1, y1 = mask_box(m, 4 / 3, RoiParams(margin=0.25, min_height_px=8))
    assert 140 <= y0 <= 145 and 185 <= y1 <= 200 and x0 > 250


def test_jitter_stays_in_the_frame_and_keeps_the_aspect():
    rng = np.random.default_rng(0)
    for _ in range(200):
        x0, y0, x1, y1 = jitter_box((500, 300, 640, 360), (360, 640), rng)
        assert 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 360
        assert (x1 - x0) / (y1 - y0) == pytest.approx(140 / 60, rel=0.05)


def test_a_boxed_result_is_the_crop_in_the_box_and_background_outside():
    crop = np.zeros((3, 4, 4), np.float32)
    crop[2] = 1.0
    crop[1, 0, 0], crop[2, 0, 0] = 0.7, 0.3         # one femur pixel in the box's corner
    fp = FrameProbabilities(crop, (5, 2, 9, 6), (10, 20))
    out = fp.full()
    assert out.shape == (3, 10, 20) and out[2, 2:6, 5:9].sum() == pytest.approx(15.3)
    assert out[0, 2:6, 5:9].max() == 0.0 and out[0].sum() == 200 - 16 and out[1].sum() == np.float32(0.7)
    # the mask and the confidences read the box alone, as they would read the whole frame
    assert np.array_equal(fp.class_mask(), class_mask(out))
    assert fp.class_mask()[2, 5] == 1 and fp.class_mask()[3, 6] == 2 and fp.class_mask()[0, 0] == 0
    mask = class_mask(out)
    assert fp.class_confidence(mask) == class_confidence(out, mask) == {1: np.float32(0.7), 2: 1.0}
    with pytest.raises(ValueError, match="background"):
        fp.class_confidence(mask, classes=(0, 1))
    whole = FrameProbabilities(out, None, (10, 20))
    assert whole.full() is out and np.array_equal(whole.class_mask(), mask)


def test_the_box_takes_the_knee_not_a_far_false_positive():
    prob = np.zeros((3, 360, 640), np.float32)
    prob[0] = 1.0
    knee = (slice(150, 190), slice(300, 340))
    prob[0][knee], prob[1][knee] = 0.1, 0.9         # femur, confidently
    tib = (slice(196, 206), slice(305, 335))        # the tibia 6 px below: the same cluster
    prob[0][tib], prob[2][tib] = 0.2, 0.8
    glove = (slice(20, 60), slice(20, 50))          # a glove taken for bone, far away
    prob[0][glove], prob[1][glove] = 0.5, 0.5
    x0, y0, x1, y1 = probability_box(prob, 4 / 3, RoiParams(margin=0.25))
    assert x0 > 200 and y0 > 100 and y1 >= 206     # the knee with its tibia, not the glove


class _BlockModel(torch.nn.Module):
    """A fixed 'network': class 1 where the red channel is high (a stand-in with known output)."""
    head = "softmax"

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def forward(self, x):
        red = x[:, :1]
        return torch.cat([-red * 4, red * 4, torch.full_like(red, -10.0)], 1)

    @staticmethod
    def probabilities(logits):
        return logits.softmax(1)


def test_two_pass_prediction_segments_the_crop_at_input_size():
    # a 6x6 px bone in a 360x640 frame: at 32x64 input the one pass sees ~0.5 px of it
    rgb = np.zeros((360, 640, 3), np.uint8)
    rgb[100:130, 300:330, 0] = 255                  # coarse pass finds this block
    rgb[112:118, 312:318, 0] = 255
    model = _BlockModel()
    one = predict_probabilities(model, [rgb], (32, 64), device="cpu")[0]
    two = predict_probabilities(model, [rgb], (32, 64), device="cpu", roi=RoiParams(min_bone_px=5))[0]
    truth = rgb[..., 0] > 0
    err_one = np.mean((one.argmax(0) == 1) != truth)
    err_two = np.mean((two.argmax(0) == 1) != truth)
    assert err_two < err_one
    # outside the knee's box: background
    assert (two.argmax(0)[:50, :50] == 0).all()


def test_class_weights_raise_the_small_class_loss_share():
    torch.manual_seed(0)
    target = torch.zeros(1, 20, 20, dtype=torch.long)
    target[0, :2, :2] = 2                           # 1 % of the pixels
    logits = torch.zeros(1, 3, 20, 20)
    logits[:, 0] = 3.0                              # predicts background everywhere
    plain = float(dice_ce_loss(logits, target, 3))
    weighted = float(dice_ce_loss(logits, target, 3, class_weights="inverse_sqrt"))
    assert weighted > plain
    with pytest.raises(InputError, match="class_weights"):
        TrainConfig(class_weights="median")
    with pytest.raises(InputError, match="roi_share"):
        TrainConfig(roi_share=1.5)
    assert TrainConfig().roi() is None and TrainConfig(roi_share=0.5, roi_margin=0.2).roi().margin == 0.2


def test_given_boxes_replace_the_coarse_pass():
    rgb = np.zeros((360, 640, 3), np.uint8)
    rgb[112:118, 312:318, 0] = 255                  # a bone too small for the coarse pass at 32x64
    model = _BlockModel()
    roi = RoiParams(min_bone_px=5)
    blind = predict_probabilities(model, [rgb], (32, 64), device="cpu", roi=roi)[0]
    told = predict_probabilities(model, [rgb], (32, 64), device="cpu", roi=roi, boxes=[(290, 100, 340, 130)])[0]
    truth = rgb[..., 0] > 0
    assert ((told.argmax(0) == 1) == truth).mean() > ((blind.argmax(0) == 1) == truth).mean()
    assert (told.argmax(0) == 1)[114, 314]


class _CountingModel(_BlockModel):
    def __init__(self):
        super().__init__()
        self.images = 0

    def forward(self, x):
        self.images += len(x)
        return super().forward(x)


def test_the_boxed_prediction_is_the_whole_frame_pass_then_the_crop_pasted():
    # the reference composed by hand: whole-frame probabilities at the frame's size, the box
    # around their bones, the crop segmented and resized into it, background elsewhere
    rgb = np.zeros((360, 640, 3), np.uint8)
    rgb[100:130, 300:330, 0] = 255
    rgb[112:118, 312:318, 0] = 180
    blank = np.zeros_like(rgb)                      # no bone: the whole frame as it is
    model, roi = _CountingModel(), RoiParams(min_bone_px=5)
    coarse = probabilities_at_input(model, [rgb], (32, 64), "cpu", 4)[0]
    x0, y0, x1, y1 = probability_box(coarse, 2.0, roi)
    fine = probabilities_at_input(model, [rgb[y0:y1, x0:x1]], (32, 64), "cpu", 4)[0]
    ref = np.zeros_like(coarse)
    ref[0] = 1.0
    for c in range(3):
        ref[c, y0:y1, x0:x1] = fine[c]
    ref_blank = probabilities_at_input(model, [blank], (32, 64), "cpu", 4)[0]
    model.images = 0
    got, none = predict_boxed(model, [rgb, blank], (32, 64), device="cpu", roi=roi)
    assert got.box == (x0, y0, x1, y1) and np.array_equal(got.full(), ref)
    assert none.box is None and np.array_equal(none.full(), ref_blank)
    assert model.images == 3                        # two whole frames, one crop
    # a frame whose box is known skips the whole-frame pass, with the same result
    model.images = 0
    (told,) = predict_boxed(model, [rgb], (32, 64), device="cpu", roi=roi, boxes=[(x0, y0, x1, y1)])
    assert model.images == 1 and np.array_equal(told.full(), ref)
    assert np.array_equal(predict(model, [rgb], (32, 64), device="cpu", roi=roi)[0], class_mask(ref))


def test_upright_turns_the_tibia_to_femur_direction_to_the_top_and_back():
    """Femur to the right of the tibia (the knee lying on its side): a quarter turn
    counter-clockwise as displayed puts the femur above; the inverse maps points back exactly;
    without both bones, the identity."""
    import cv2

    from kneenav_pipeline.lib.segmentation.roi import apply_affine, invert_affine, upright_affine

    labels = np.zeros((100, 200), np.uint8)
    labels[40:60, 20:40] = 2
    labels[40:60, 100:120] = 1
    A = upright_affine(labels)
    # a counter-clockwise quarter turn as displayed (v down) about the bones' centroid (69.5, 49.5)
    np.testing.assert_allclose(A[:, :2], [[0.0, 1.0], [-1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(apply_affine(A, [[69.5, 49.5]]), [[69.5, 49.5]], atol=1e-9)
    turned = cv2.warpAffine(labels, A, (200, 100), flags=cv2.INTER_NEAREST)
    fy, fx = np.nonzero(turned == 1)
    ty, tx = np.nonzero(turned == 2)
    assert fy.mean() < ty.mean() - 70 and abs(fx.mean() - tx.mean()) < 1
    np.testing.assert_allclose(apply_affine(invert_affine(A), apply_affine(A, [[3.0, 4.0]])), [[3.0, 4.0]])
    labels[labels == 2] = 0
    np.testing.assert_array_equal(upright_affine(labels), np.eye(3)[:2])
    np.testing.assert_array_equal(upright_affine(None), np.eye(3)[:2])
