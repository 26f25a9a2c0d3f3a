"""A landmark model version trained on a data root's train-role sessions, by either method
(:mod:`.models`): what the ``landmark_model`` asset runs, and ``bench landmarks`` runs for both.

``binary``: the thesis's per-landmark U-Nets, their configuration from a leave-one-subject-out
search on the search landmark. ``heatmap``: one network for the knee (every landmark of both
bones its channels) with the configured ``heatmap``
parameters (no search: the search scores binary masks by IoU, which says nothing of a heatmap's
peak), started from the bone segmentation model's weights when ``init_from_segmentation`` (its
encoder and decoder already know the knee in these frames; no download) and trained on every knee
shown as a right knee.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

from ..errors import InputError
from ..layout import DataLayout


@dataclass
class TrainedVersion:
    """``version`` (folder name), ``folder``, ``index`` (its index.json), ``rows`` (one per
    landmark: trained or the reason, frames, training seconds), the binary search's ``search``
    summary and ``per_fold`` table (None for heatmap), and the wall ``seconds`` of it all."""

    version: str
    folder: Path
    index: dict
    rows: list
    search: object = None
    per_fold: object = None
    seconds: float = 0.0


def _tables(layout: DataLayout, sessions) -> dict:
    import pandas as pd

    t = lambda a, s: pd.read_parquet(layout.table_path(a, s))  # noqa: E731
    return {s: (t("landmark_labels", s), t("inpainted_frames", s), t("propagated_labels", s)) for s in sessions}


def train_landmark_version(layout: DataLayout, subject_of: dict[str, str], p, *, method: str | None = None,
                           models_dir: Path | None = None, vgg11_weights: str | None = None,
                           device: str = "auto", log=print) -> TrainedVersion:
    """Train a version on the sessions ``subject_of`` ({session: subject}) with the landmark stage
    parameters ``p`` (``method`` overrides ``p.method``), under ``models_dir`` (default the root's
    ``models/landmarks``)."""
    from ..segmentation.config import TrainConfig
    from ..segmentation.search import best_config, run_search, sample_configs
    from ..segmentation.train import fingerprint
    from .stages import knee_training_samples, landmark_list, training_samples
    from .training import landmark_config, summarize_landmark_search, train_heatmap_models, train_landmark_models

    if not subject_of:
        raise InputError("no train-role session has landmark_labels: materialize landmark_labels first")
    method = method or p.method
    t0 = time.perf_counter()
    tables = _tables(layout, subject_of)
    kinds = {lm.key: lm.kind for lm in landmark_list(next(iter(tables.values()))[0])}
    base = {"batch_size": p.batch_size, "seed": p.seed, "augment": p.augment, "precision": p.train_precision}
    extra = {"sessions": sorted(subject_of)}
    search = per_fold = None
    models_dir = Path(models_dir or layout.model_dir("landmarks"))
    if method == "heatmap":
        h = p.heatmap
        cfg = TrainConfig(epochs=h.epochs, learning_rate=h.learning_rate, lr_schedule=h.lr_schedule, dropout=h.dropout,
                          decoder_filters=h.decoder_filters, input_size=tuple(h.input_size), head="heatmap",
                          roi_share=h.roi_share, roi_margin=h.roi_margin, heatmap_sigma_px=h.sigma_px,
                          upright=h.upright, presence_maps=h.presence_maps,
                          **{**base, "batch_size": h.batch_size or p.batch_size})
        from ..manifest import load_manifest

        # one network for the knee: every landmark of both bones a channel (or two), trained once
        samples, channels, positives = {"knee": []}, {}, {}
        # every knee is shown to the network as a right knee: medial and lateral are then always on
        # the same side of the image (locate() mirrors a left knee's frames the same way)
        left = {s for s in tables if load_manifest(layout.manifest_path(s)).knee_side == "left"}
        for s in sorted(tables):
            labels, inpainted, propagated = tables[s]
            got, channels["knee"], pos = knee_training_samples(layout, s, labels, inpainted, propagated,
                                                               mirror=s in left)
            samples["knee"] += got
            for k, n in pos.items():
                positives[k] = positives.get(k, 0) + n
        fp = fingerprint([x for v in samples.values() for x in v[:1]])[:8]
        folder = models_dir / f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{fp}"
        init = None
        if h.init_from_segmentation:
            from ..discovery import latest_model_version

            seg = latest_model_version(layout, "segmentation")
            init = str(layout.model_dir("segmentation", seg) / "model.pt") if seg else None
            log(f"heatmap networks start from segmentation model {seg}" if seg else
                "no segmentation model: heatmap networks start from scratch")
        if init or vgg11_weights:
            # blocks kept at trained weights; a random encoder's blocks would stay random
            cfg = replace(cfg, frozen_blocks=h.frozen_blocks)
        elif h.frozen_blocks:
            log(f"no starting weights: heatmap.frozen_blocks ({h.frozen_blocks}) not applied, every block trains")
        index = train_heatmap_models(samples, channels, positives, cfg, folder, min_visible_frames=p.min_visible_frames,
                                     kinds=kinds, vgg11_weights=vgg11_weights, init_weights=init, device=device,
                                     log=log, extra={**extra, "canonical_side": "right", "init_weights": init,
                                                     "frame_size": training_frame_size(samples["knee"])},
                                     max_steps=h.max_steps, line_fit=h.line_fit)
        frames_of = {k: len(samples["knee"]) for k in kinds}
    elif method == "binary":
        if p.search_landmark not in kinds:
            raise InputError(f"search landmark {p.search_landmark!r} is not among the landmarks {sorted(kinds)}")

        def samples_of(key):
            return {s: training_samples(layout, s, labels, inpainted, key, propagated)
                    for s, (labels, inpainted, propagated) in tables.items()}

        configs = sample_configs(p.search_space, p.trials, p.seed, base, head="sigmoid", num_classes=1)
        per_fold = run_search(samples_of(p.search_landmark), subject_of, configs, vgg11_weights=vgg11_weights,
                              device=device, log=log)
        search = summarize_landmark_search(per_fold)
        cfg = landmark_config(best_config(search, base))
        samples = {}
        for key in kinds:
            per_session = samples_of(key)
            samples[key] = [x for s in sorted(per_session) for x in per_session[s]]
        fp = fingerprint([x for v in samples.values() for x in v[:1]])[:8]
        folder = models_dir / f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{fp}"
        index = train_landmark_models(samples, cfg, folder, min_visible_frames=p.min_visible_frames,
                                      vgg11_weights=vgg11_weights, device=device, log=log, kinds=kinds,
                                      extra={**extra, "search_best": search.iloc[0].to_dict()})
        frames_of = {k: len(v) for k, v in samples.items()}
    else:
        raise InputError(f"landmark method must be heatmap or binary, got {method!r}")
    rows = [{"landmark": k, "method": method, "trained": k in index["models"], "reason": index["skipped"].get(k, ""),
             "frames": index["models"].get(k, {}).get("frames", frames_of[k]),
             "positive_frames": index["models"].get(k, {}).get("positive_frames"),
             "train_seconds": index["models"].get(k, {}).get("train_seconds"), "version": folder.name,
             "path": str(folder)} for k in kinds]
    return TrainedVersion(folder.name, folder, index, rows, search, per_fold, time.perf_counter() - t0)


def training_frame_size(samples: list) -> list[int] | None:
    """[H, W] px of the training frames (the most common over the sessions' first frames; None
    without samples): prediction shrinks wider frames to it (:func:`.heatmap.network_views`)."""
    from collections import Counter

    import cv2

    first: dict[str, object] = {}
    for x in samples:
        first.setdefault(x.key.split("/")[0], x.image)
    sizes = [cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape[:2] for path in first.values()]
    return list(Counter(sizes).most_common(1)[0][0]) if sizes else None
