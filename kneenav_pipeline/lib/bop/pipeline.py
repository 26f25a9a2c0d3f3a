"""`kneenav bop`: masks -> clouds -> poses on every image of a BOP dataset that has depth, written
as BOP CSV and scored; and the mask network (UNet11 trained on synthetic composites)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from .dataset import BopDataset, BopImage
from .estimate import ObjectModel, estimate_image, load_models, oracle_masks, prepare_registration
from .results import Estimate

DEFAULT_BACKGROUNDS = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "rgbd"


def depth_images(ds: BopDataset) -> list[BopImage]:
    """The annotated images that have a depth image (a depth-based method runs only there)."""
    return [im for sid in ds.scene_ids() for im in ds.images(sid) if im.depth_path is not None]


def train_mask_model(ds: BopDataset, models: dict[int, ObjectModel], out_dir: Path, *, images: int = 400,
                     epochs: int = 8, input_size=(192, 256), backgrounds: Path = DEFAULT_BACKGROUNDS,
                     device: str = "auto", log=print) -> Path:
    """Train a UNet11 (one class per object, in ``sorted(models)`` order, 0 = background) on
    ``images`` synthetic composites; saves the checkpoint in ``out_dir`` and returns it."""
    import tempfile

    from ..segmentation.config import TrainConfig
    from ..segmentation.predict import evaluate
    from ..segmentation.train import fingerprint, save_checkpoint, train_model
    from .synthetic import background_images, write_training_set

    bgs = background_images(backgrounds)
    if not bgs:
        raise InputError(f"no background photographs (jpg/png/ppm) under {backgrounds}")
    obj_ids = sorted(models)
    first = depth_images(ds) or [im for sid in ds.scene_ids() for im in ds.images(sid)]
    intr = first[0].intrinsics
    with tempfile.TemporaryDirectory(prefix="kneenav-bop-synthetic-") as tmp:
        samples = write_training_set([models[o] for o in obj_ids], intr, bgs, Path(tmp), count=images + 40, progress=log)
        train, val = samples[:images], samples[images:]
        cfg = TrainConfig(epochs=epochs, learning_rate=1e-3, decoder_filters=16, input_size=tuple(input_size),
                          batch_size=4, num_classes=len(obj_ids) + 1)
        step = {"n": 0}

        def quiet(msg: str) -> None:
            step["n"] += 1
            if msg.startswith("epoch ") and (" step " not in msg or step["n"] % 25 == 0):
                log(msg)

        result = train_model(train, cfg, device=device, log=quiet)
        metrics = _mask_metrics(result.model, val, cfg, obj_ids)
        log(f"synthetic validation: mean IoU {metrics['mean_iou']:.3f} over {len(val)} images")
        return save_checkpoint(out_dir, result.model, cfg, metrics=metrics, data_fingerprint=fingerprint(train),
                               extra={"obj_ids": obj_ids, "synthetic_images": images,
                                      "backgrounds": [str(p) for p in bgs], "train_seconds": result.seconds})


def _mask_metrics(model, samples, cfg, obj_ids) -> dict:
    from ..segmentation.metrics import iou_dice
    from ..images import read_rgb
    from ..segmentation.labels import load_label
    from ..segmentation.predict import predict

    preds = predict(model, [read_rgb(s.image) for s in samples], cfg.input_size)
    per = {o: [] for o in obj_ids}
    for p, s in zip(preds, samples):
        for c, (iou, _) in iou_dice(p, load_label(s.label), classes=range(1, len(obj_ids) + 1)).items():
            if iou == iou:
                per[obj_ids[c - 1]].append(iou)
    med = {f"iou_obj_{o}": float(np.median(v)) if v else float("nan") for o, v in per.items()}
    vals = [v for v in med.values() if v == v]
    return {**med, "mean_iou": float(np.mean(vals)) if vals else float("nan")}


def model_masks(img: BopImage, model, cfg, obj_ids: list[int]) -> tuple[dict[int, np.ndarray], float]:
    """({obj_id: mask}, seconds) from the network: per class, its largest connected component."""
    import cv2

    from ..segmentation.predict import predict

    t0 = time.perf_counter()
    pred = predict(model, [img.rgb()], cfg.input_size)[0]
    out = {}
    for c, oid in enumerate(obj_ids, start=1):
        m = (pred == c).astype(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        if n > 1:
            k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            out[oid] = lab == k
    return out, time.perf_counter() - t0


def run_bop(dataset: str | Path, masks: str, method: str = "kneenav", *, model_dir: Path | None = None,
            train_images: int = 400, epochs: int = 8, input_size=(192, 256),
            backgrounds: Path = DEFAULT_BACKGROUNDS, models: dict[int, ObjectModel] | None = None,
            targets: list[dict] | None = None, log=print) -> tuple[list[Estimate], dict]:
    """Estimate poses on every depth image of ``dataset``; returns (estimates, mask quality).
    ``models``: the dataset's objects already loaded (:func:`.estimate.load_models`), else loaded here.
    ``targets``: BOP targets (``BopDataset.targets``: {scene_id, im_id, obj_id, inst_count}) to
    estimate, and only those; None: every annotated object of every image with depth."""
    from ..segmentation.train import load_checkpoint

    if masks not in ("oracle", "model"):
        raise InputError(f"--masks must be oracle or model, got {masks!r}")
    ds = BopDataset(dataset)
    images = depth_images(ds)
    if not images:
        raise InputError(f"BOP dataset {ds.root}: no annotated image has a depth image")
    wanted = None
    if targets is not None:
        wanted = {}
        for t in targets:
            wanted.setdefault((int(t["scene_id"]), int(t["im_id"])), set()).add(int(t["obj_id"]))
        images = [im for im in images if (im.scene_id, im.im_id) in wanted]
        if not images:
            raise InputError(f"BOP dataset {ds.root}: none of the {len(wanted)} targeted images has a depth image")
    models = models or load_models(ds, sorted(ds.objects))
    net = cfg = None
    if masks == "model":
        if model_dir is None:
            raise InputError("--masks model needs a model folder (--model DIR)")
        if not (Path(model_dir) / "checkpoint.json").is_file():
            log(f"training the mask network into {model_dir} ({train_images} synthetic images, {epochs} epochs)")
            train_mask_model(ds, models, Path(model_dir), images=train_images, epochs=epochs, input_size=input_size,
                             backgrounds=Path(backgrounds), log=log)
        net, cfg, meta = load_checkpoint(Path(model_dir))
        if sorted(meta.get("obj_ids", [])) != sorted(models):
            raise InputError(f"mask model {model_dir} was trained for objects {meta.get('obj_ids')}, "
                             f"the dataset has {sorted(models)}")
    log(f"model preparation ({method}, once per object; not in the per-image time): "
        f"{prepare_registration(models, method):.1f} s")
    estimates, quality = [], {}
    for n, img in enumerate(images):
        depth = img.depth_mm()
        oracle = oracle_masks(img, models, depth)
        extra = 0.0
        if masks == "oracle":
            use = oracle
        else:
            use, extra = model_masks(img, net, cfg, sorted(models))
        if wanted is not None:          # the targets' objects only
            keep = wanted[(img.scene_id, img.im_id)]
            oracle = {o: m for o, m in oracle.items() if o in keep}
            use = {o: m for o, m in use.items() if o in keep}
        for oid, m in oracle.items():
            pm = use.get(oid)
            inter = float((m & pm).sum()) if pm is not None else 0.0
            union = float((m | pm).sum()) if pm is not None else float(m.sum())
            quality[(img.scene_id, img.im_id, oid)] = inter / union if union else float("nan")
        ests = estimate_image(img, use, models, method, extra_seconds=extra)
        estimates += ests
        log(f"image {n + 1}/{len(images)} (scene {img.scene_id}, image {img.im_id}): {len(ests)} poses, "
            f"{ests[0].time_s if ests else 0.0:.1f} s")
    return estimates, quality
