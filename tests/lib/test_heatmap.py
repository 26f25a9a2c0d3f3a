"""Heatmap landmarks: targets, the sub-pixel reading, and a network of the heatmap head that
learns to find a point it is shown."""

import cv2
import numpy as np

from kneenav_pipeline.lib.landmarks.heatmap import heatmaps, read_point
from kneenav_pipeline.lib.segmentation.heatmaps import gaussian_heatmaps


def _gaussian(shape, u, v, sigma):
    vv, uu = np.mgrid[: shape[0], : shape[1]]
    return np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma ** 2)).astype(np.float32)


def test_targets_are_gaussians_on_the_points_and_empty_elsewhere():
    t = gaussian_heatmaps([(0, (20.4, 15.0)), (2, (70.0, 10.0))], 3, (40, 60), sigma_px=2.0)
    assert t.shape == (3, 40, 60) and t[1].max() == 0
    assert np.unravel_index(np.argmax(t[0]), t[0].shape) == (15, 20) and np.isclose(t[0, 15, 20], np.exp(-0.16 / 8))
    assert np.isclose(t[0, 15, 22], np.exp(-1.6 ** 2 / 8), atol=1e-6)
    # a point outside the grid leaves a tail, not a peak on the edge
    assert t[2].max() < 0.01


def test_training_moves_the_points_with_the_image(tmp_path):
    """The dataset's targets peak where the drawn dot is, after the mirror, the crop and the
    resize (the augmentation moves keypoints with albumentations' own code)."""
    from kneenav_pipeline.lib.segmentation.config import Sample, TrainConfig
    from kneenav_pipeline.lib.segmentation.train import TrainingDataset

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
        assert target.shape == (2, 64, 96) and float(target[1].max()) == 0.0
        peak = np.unravel_index(int(target[0].argmax()), (64, 96))
        bright = np.unravel_index(int(x.sum(0).argmax()), (64, 96))         # the dot in the network's input
        assert np.hypot(peak[0] - bright[0], peak[1] - bright[1]) <= 1.5, (mirror, peak, bright)


def test_a_point_is_read_with_sub_pixel_accuracy():
    heat = 0.8 * _gaussian((60, 80), 31.3, 22.6, 2.5)
    pt, conf = read_point(heat, min_peak=0.3)
    assert np.hypot(pt[0] - 31.3, pt[1] - 22.6) < 0.05 and np.isclose(conf, heat.max())
    assert read_point(0.2 * heat, min_peak=0.3)[0] is None
    # a second, weaker bump away from the peak does not pull the reading
    pt2, _ = read_point(heat + 0.5 * _gaussian((60, 80), 60.0, 40.0, 2.5), min_peak=0.3)
    assert np.hypot(pt2[0] - 31.3, pt2[1] - 22.6) < 0.05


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
    cfg = TrainConfig(epochs=12, learning_rate=5e-4, decoder_filters=16, input_size=(64, 96), batch_size=8,
                      head="heatmap", num_classes=1, roi_share=1.0, augment=False, heatmap_sigma_px=1.5)
    model = train_model(train, cfg, log=lambda m: None).model
    errors = []
    for paths, (u, v), bone in made[32:]:
        rgb = cv2.imread(str(paths[0]))[..., ::-1].copy()
        from kneenav_pipeline.lib.landmarks.heatmap import bone_box

        heat = heatmaps(model, cfg, [rgb], [bone_box(bone, cfg.input_size, cfg.roi())])[0][0]
        pt, conf = read_point(heat, 0.2)
        errors.append(np.inf if pt is None else np.hypot(pt[0] - u, pt[1] - v))
    assert np.median(errors) < 3.0, errors


def test_a_peak_on_the_frame_edge_is_read():
    heat = _gaussian((30, 40), 0.0, 29.0, 2.0)
    pt, conf = read_point(heat, 0.3)
    assert pt is not None and pt[0] < 1.0 and pt[1] > 28.0 and np.isclose(conf, 1.0)
