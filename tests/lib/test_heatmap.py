"""Heatmap landmarks: targets, the soft-argmax reading and presence, and a network of the heatmap
head that learns to find a point it is shown."""

import cv2
import numpy as np
import pytest
import torch

from kneenav_pipeline.lib.landmarks.heatmap import bone_box, locate_points, network_views
from kneenav_pipeline.lib.segmentation.heatmaps import (gaussian_maps, heatmap_loss, keypoint_pairs, line_ends,
                                                         peak_points, point_targets, presence_logits, segment_maps,
                                                         soft_argmax, spatial_variance, split_logits)


def test_targets_are_the_points_inside_the_grid():
    t = point_targets([(0, (20.4, 15.0)), (2, (70.0, 10.0))], 3, (40, 60))
    assert t.shape == (3, 3) and t.dtype == np.float32
    assert np.allclose(t[0], [20.4, 15.0, 1.0]) and not t[1].any()
    # a point outside the grid is not visible: no target on the edge
    assert not t[2].any()


def test_soft_argmax_and_presence_by_hand():
    """Two pixels of equal logit: the expectation is their midpoint; a level shift of the logits
    moves only the presence (log of the mean exp-logit)."""
    logits = torch.full((1, 1, 4, 6), -30.0)
    logits[0, 0, 1, 2] = logits[0, 0, 3, 4] = 5.0
    uv, prob = soft_argmax(logits)
    assert torch.allclose(uv[0, 0], torch.tensor([3.0, 2.0]), atol=1e-6)
    assert torch.isclose(prob.sum(), torch.tensor(1.0))
    assert torch.isclose(presence_logits(logits)[0, 0], torch.tensor(float(np.log(2 * np.exp(5.0) / 24))), atol=1e-4)
    assert torch.allclose(soft_argmax(logits + 7.0)[0], uv)
    assert torch.isclose(presence_logits(logits + 7.0)[0, 0] - presence_logits(logits)[0, 0], torch.tensor(7.0))


def test_the_loss_is_lowest_on_the_target():
    """A map shaped like the target's Gaussian on the point scores lower than the same map 3 px
    off, and an invisible channel costs only its presence."""
    target = torch.tensor([[[12.0, 9.0, 1.0], [0.0, 0.0, 0.0]]])
    g = gaussian_maps(target[..., :2], (20, 30), 2.0)
    on = torch.log(g + 1e-9)
    off = torch.roll(on, 3, dims=-1)
    assert heatmap_loss(on, target, 2.0) < heatmap_loss(off, target, 2.0)
    assert torch.isclose(g.flatten(2).sum(-1), torch.ones(1, 2)).all()
    assert torch.allclose(soft_argmax(on)[0][0, 0], torch.tensor([12.0, 9.0]), atol=1e-3)


def test_presence_maps_leave_the_location_maps_to_the_location_loss():
    """With presence maps, a frame labelled "not visible" sends no gradient into the location
    map; on the shared map (the first design) it pushes the map down where it peaks. A channel
    the frame says nothing of (-1) costs nothing either way."""
    g = gaussian_maps(torch.tensor([[[12.0, 9.0]]]), (20, 30), 2.0)
    loc = torch.log(g + 1e-9)
    both = torch.cat([loc, torch.zeros_like(loc)], 1).requires_grad_(True)
    located, presence = split_logits(both, presence_maps=True)
    assert torch.equal(located, both[:, :1]) and torch.isclose(presence[0, 0], torch.tensor(0.0), atol=1e-6)
    absent = torch.tensor([[[0.0, 0.0, 0.0]]])
    heatmap_loss(both, absent, 2.0, presence_maps=True).backward()
    assert both.grad[:, :1].abs().max() == 0 and both.grad[:, 1:].abs().max() > 0
    shared = loc.clone().requires_grad_(True)
    heatmap_loss(shared, absent, 2.0).backward()
    assert shared.grad[0, 0, 9, 12] > 0                       # descent lowers the peak
    unknown = torch.tensor([[[0.0, 0.0, -1.0]]])
    assert heatmap_loss(both.detach(), unknown, 2.0, presence_maps=True) == 0


def test_wider_frames_are_shrunk_to_the_training_frames_and_points_map_back():
    """A 1920x1080 frame for a network trained on 640x360 frames is seen at 640x360 (a dot at
    frame px (960.5, 540.5) lands on view px ~ (320, 180)); the affine back and the px scale
    undo it; a frame at the training size, or narrower, is seen as it is."""
    from kneenav_pipeline.lib.segmentation.roi import apply_affine, invert_affine

    big = np.zeros((1080, 1920, 3), np.uint8)
    big[539:543, 959:963] = 255
    mask = np.zeros((1080, 1920), np.uint8)
    mask[400:700, 800:1100] = 1
    (view,), (view_mask,), (back,), (px_per,) = network_views([big], [mask], frame_size=(360, 640))
    assert view.shape == (360, 640, 3) and view_mask.shape == (360, 640) and px_per == pytest.approx(3.0)
    v, u = np.unravel_index(int(view.sum(-1).argmax()), view.shape[:2])
    assert abs(u - 320) <= 1 and abs(v - 180) <= 1
    np.testing.assert_allclose(apply_affine(back, apply_affine(invert_affine(back), [[960.5, 540.5]])), [[960.5, 540.5]])
    np.testing.assert_allclose(apply_affine(back, [[319.5, 179.5]]), [[959.5, 539.5]])      # centres to centres
    small = np.zeros((360, 640, 3), np.uint8)
    (same,), _, (eye,), (one,) = network_views([small], [None], frame_size=(360, 640))
    assert same is small and one == 1.0 and np.array_equal(eye, np.eye(3)[:2])


class FixedMapNet(torch.nn.Module):
    """A heatmap network whose one channel is high on a fixed block of its input: ``rows`` and
    ``cols`` map the input's (h, w) to slices (default: a 2x2 peak at the centre)."""
    head = "heatmap"

    def __init__(self, rows=lambda h: slice(h // 2 - 1, h // 2 + 1), cols=lambda w: slice(w // 2 - 1, w // 2 + 1)):
        super().__init__()
        self.p = torch.nn.Parameter(torch.zeros(1))
        self.rows, self.cols = rows, cols

    def forward(self, x):
        n, _, h, w = x.shape
        out = torch.full((n, 1, h, w), -50.0)
        out[:, :, self.rows(h), self.cols(w)] = 10.0
        return out


CentreNet = FixedMapNet      # the input's centre


class CentreCfg:
    input_size = (32, 64)


def test_points_are_mapped_back_into_the_box():
    """A network that always answers the input's centre answers the box's centre in the frame."""
    img = np.zeros((100, 200, 3), np.uint8)
    (uv, presence, spread), (uv_whole, _, spread_whole) = locate_points(CentreNet(), CentreCfg(), [img, img],
                                                                        [(40, 20, 120, 60), None])
    assert uv.shape == (1, 2, 2) and np.allclose(uv[0], [79.5, 39.5], atol=1e-4) and presence[0] > 0.9
    assert np.allclose(uv_whole[0], [99.5, 49.5], atol=1e-4)          # a point's two ends are the point
    # a 2x2 peak: each axis's variance 0.25 input px^2; frame px per input px 80/64, 40/32 and 200/64, 100/32
    assert np.isclose(spread[0], np.hypot(0.5 * 80 / 64, 0.5 * 40 / 32), atol=1e-3)
    assert np.isclose(spread_whole[0], np.hypot(0.5 * 200 / 64, 0.5 * 100 / 32), atol=1e-3)


def test_training_moves_the_points_with_the_image(tmp_path):
    """The dataset's targets peak where the drawn dot is, after the mirror, the crop and the
    resize (the augmentation moves keypoints with albumentations' own code)."""
    from kneenav_pipeline.lib.segmentation.config import Sample, TrainConfig
    from kneenav_pipeline.lib.segmentation.dataset import TrainingDataset

    img = np.zeros((120, 160, 3), np.uint8)
    cv2.circle(img, (50, 40), 2, (255, 255, 255), -1)
    bone = np.zeros((120, 160), np.uint8)
    bone[20:70, 20:90] = 1
    cv2.imwrite(str(tmp_path / "img.png"), img)
    cfg = TrainConfig(input_size=(64, 96), head="heatmap", num_classes=2, roi_share=1.0, augment=False)
    for mirror in (False, True):
        ds = TrainingDataset([Sample(tmp_path / "img.png", tmp_path / "img.png", roi_mask=bone, mirror=mirror,
                                     points=((50.0, 40.0), None))], cfg, augment=False)
        x, target = ds[0]
        assert target.shape == (2, 3) and float(target[1, 2]) == 0.0 and float(target[0, 2]) == 1.0
        bright = np.unravel_index(int(x.sum(0).argmax()), (64, 96))         # the dot in the network's input
        assert np.hypot(target[0, 1] - bright[0], target[0, 0] - bright[1]) <= 1.5, (mirror, target, bright)


def test_a_heatmap_network_learns_to_find_a_point(tmp_path):
    """Frames with a bright disc on a textured background (its 'bone' a box around it): after a
    short training the network's peak lands on held-out discs within a few px, on the crop."""
    from kneenav_pipeline.lib.segmentation.config import Sample, TrainConfig
    from kneenav_pipeline.lib.segmentation.train import train_model

    rng = np.random.default_rng(0)

    def frame(k):
        img = rng.integers(60, 110, (120, 160, 3), dtype=np.uint8)
        u, v = int(rng.integers(40, 120)), int(rng.integers(30, 90))
        cv2.circle(img, (u, v), 5, (250, 240, 230), -1)
        bone = np.zeros((120, 160), np.uint8)
        bone[v - 25:v + 25, u - 30:u + 30] = 1
        paths = [tmp_path / f"{k}_{n}.png" for n in ("img", "bone")]
        for path, a in zip(paths, (img, bone)):
            cv2.imwrite(str(path), a)
        return paths, (u, v), bone

    made = [frame(k) for k in range(40)]
    train = [Sample(p[0], p[1], str(k), roi_mask=p[1], points=(uv,)) for k, (p, uv, _) in enumerate(made[:32])]
    cfg = TrainConfig(epochs=12, learning_rate=1e-3, decoder_filters=16, input_size=(64, 96), batch_size=8,
                      head="heatmap", num_classes=1, roi_share=1.0, augment=False, heatmap_sigma_px=1.5)
    model = train_model(train, cfg, log=lambda m: None).model
    rgbs = [cv2.imread(str(paths[0]))[..., ::-1].copy() for paths, _, _ in made[32:]]
    boxes = [bone_box(bone, cfg.input_size, cfg.roi()) for _, _, bone in made[32:]]
    found = locate_points(model, cfg, rgbs, boxes)
    errors = [np.hypot(uv[0, 0, 0] - u, uv[0, 0, 1] - v) for (uv, _, _), (_, (u, v), _) in zip(found, made[32:])]
    assert np.median(errors) < 3.0, errors
    assert np.median([p[0] for _, p, _ in found]) > 0.5


def test_test_time_crops_average_the_crops_and_add_their_disagreement_to_the_spread():
    """A network that always answers the crop's centre: each crop's point is its own centre, the
    mean is their mean, and their spread between crops enters the total variance."""
    from kneenav_pipeline.lib.landmarks.heatmap import CROP_JITTER, jittered_box

    img = np.zeros((200, 400, 3), np.uint8)
    box = (100, 50, 228, 114)
    (one,), (three,) = (locate_points(CentreNet(), CentreCfg(), [img], [box], crops=c) for c in (1, 3))
    boxes = [jittered_box(box, j, img.shape[:2]) for j in CROP_JITTER[:3]]
    assert boxes == [(100, 50, 228, 114), (108, 50, 236, 114), (92, 50, 220, 114)]
    centres = np.array([[(b[0] + b[2]) / 2 - 0.5, (b[1] + b[3]) / 2 - 0.5] for b in boxes])
    np.testing.assert_allclose(three[0][0], [centres.mean(axis=0)] * 2, atol=1e-3)
    between = ((centres - centres.mean(axis=0)) ** 2).sum(-1).mean()    # (0 + 64 + 64) / 3 px^2
    assert three[2][0] == pytest.approx(np.sqrt(one[2][0] ** 2 + between), abs=1e-3)
    # a box at the image's edge stays inside it
    assert jittered_box((0, 0, 100, 50), (-0.06, -0.06, 1.1), (200, 400)) == (0, 0, 99, 50)


def test_the_peak_reading_takes_the_mode_where_the_mean_falls_between_two_bumps():
    prob = torch.zeros(1, 1, 32, 48)
    prob[0, 0, 5, 10], prob[0, 0, 5, 11], prob[0, 0, 20, 30] = 0.5, 0.1, 0.4
    # the mode's 7x7 window holds (10, 5) and (11, 5): u = (10 x 0.5 + 11 x 0.1) / 0.6
    np.testing.assert_allclose(peak_points(prob)[0, 0].numpy(), [61 / 6, 5.0], atol=1e-5)
    uv, _ = soft_argmax(torch.log(prob.clamp(min=1e-30)))
    np.testing.assert_allclose(uv[0, 0].numpy(), [18.1, 11.0], atol=1e-3)      # between the bumps


# ------------------------------------------------------------------ line channels
def test_line_channels_take_two_keypoints_and_their_target_is_the_segment():
    """Channels 0 (point), 1 (line), 2 (point) read keypoints 0, 1-2, 3. The segment's map is a
    band: flat along the segment, Gaussian across it, its mean the segment's midpoint; a point's
    map is the point's Gaussian."""
    assert keypoint_pairs(3, (1,)) == ([0, 1, 3], [0, 2, 3]) and keypoint_pairs(2) == ([0, 1], [0, 1])
    a, b = torch.tensor([[[6.0, 10.0]]]), torch.tensor([[[26.0, 10.0]]])
    band = segment_maps(a, b, (20, 40), 1.5)
    assert torch.isclose(band.sum(), torch.tensor(1.0))
    assert torch.isclose(band[0, 0, 10, 8], band[0, 0, 10, 20]) and band[0, 0, 12, 20] < 0.5 * band[0, 0, 10, 20]
    uv, _ = soft_argmax(torch.log(band + 1e-12))
    np.testing.assert_allclose(uv[0, 0].numpy(), [16.0, 10.0], atol=1e-3)
    assert torch.allclose(segment_maps(a, a, (20, 40), 1.5), gaussian_maps(a, (20, 40), 1.5))


def test_the_line_loss_wants_the_line_not_its_visible_ends():
    """A map on the whole line scores lower against a target whose visible segment is its left
    half than a map turned 20 deg; both ends of a line must be visible for the channel to be."""
    full = segment_maps(torch.tensor([[[6.0, 10.0]]]), torch.tensor([[[34.0, 10.0]]]), (20, 40), 1.5)
    turned = segment_maps(torch.tensor([[[6.0, 5.0]]]), torch.tensor([[[34.0, 15.0]]]), (20, 40), 1.5)
    half = torch.tensor([[[6.0, 10.0, 1.0], [20.0, 10.0, 1.0]]])
    on, off = torch.log(full + 1e-9), torch.log(turned + 1e-9)
    assert heatmap_loss(on, half, 1.5, line_channels=(0,)) < heatmap_loss(off, half, 1.5, line_channels=(0,))
    one_end = torch.tensor([[[6.0, 10.0, 1.0], [0.0, 0.0, 0.0]]])
    presence = torch.zeros(1, 1, 20, 40, requires_grad=True)
    heatmap_loss(torch.cat([on, presence], 1), one_end, 1.5, presence_maps=True, line_channels=(0,)).backward()
    assert presence.grad.sum() > 0                              # a "not visible" target lowers presence


def test_line_ends_by_hand():
    """A uniform segment 20 px long has variance 20^2 / 12 along it: the fit's ends lie 10 px
    either side of its mean, ordered top first; the spread is the root of the minor variance."""
    cov = np.array([[[400 / 12, 0.0], [0.0, 0.25]], [[0.0, 0.0], [0.0, 0.0]]])
    c45 = 0.5 * np.array([[1.0, 1.0], [1.0, 1.0]]) * (400 / 12)
    ends, spread = line_ends(np.array([[50.0, 20.0], [5.0, 5.0]]), cov)
    np.testing.assert_allclose(ends[0], [[40.0, 20.0], [60.0, 20.0]], atol=1e-9)
    np.testing.assert_allclose(ends[1], [[5.0, 5.0], [5.0, 5.0]], atol=1e-9)
    np.testing.assert_allclose(spread, [0.5, 0.0], atol=1e-9)
    (e45,), _ = line_ends(np.array([[0.0, 0.0]]), c45[None])
    np.testing.assert_allclose(e45, [[-10 / np.sqrt(2)] * 2, [10 / np.sqrt(2)] * 2], atol=1e-9)
    # the map's covariance: a diagonal band's u and v co-vary
    diag = segment_maps(torch.tensor([[[4.0, 4.0]]]), torch.tensor([[[24.0, 24.0]]]), (30, 30), 1.0)
    uv, prob = soft_argmax(torch.log(diag + 1e-12))
    var_u, var_v, cov_uv = (float(x) for x in spatial_variance(uv, prob))
    assert cov_uv > 0.9 * var_u and var_u == pytest.approx(var_v, rel=1e-4)


def BandNet():
    """A horizontal band 2 rows high across the middle half of the input."""
    return FixedMapNet(cols=lambda w: slice(w // 4, 3 * w // 4))


class BandCfg:
    input_size = (32, 64)
    line_channels = (0,)


def test_a_line_channel_is_read_by_its_line_fit_in_frame_px():
    """The band spans input columns 16-47 (32 px: variance (32^2 - 1) / 12): the fit's ends
    lie sqrt(3 var) either side of its centre, scaled into the box (2 frame px per input px)."""
    img = np.zeros((100, 200, 3), np.uint8)
    ((ends, presence, spread),) = locate_points(BandNet(), BandCfg(), [img], [(20, 10, 148, 74)])
    half = np.sqrt(3 * (32 ** 2 - 1) / 12) * 2.0
    centre = np.array([20 + (31.5 + 0.5) * 2 - 0.5, 10 + (15.5 + 0.5) * 2 - 0.5])
    np.testing.assert_allclose(ends[0], [centre - [half, 0], centre + [half, 0]], atol=1e-3)
    assert spread[0] == pytest.approx(0.5 * 2.0, abs=1e-3) and presence[0] > 0.9
