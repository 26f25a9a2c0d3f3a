"""Leave-one-subject-out cross-validated random search (thesis Table 3.5), and label propagation.

Folds: each training subject in turn is the validation fold; its sessions never appear in the
training part (several sessions of one knee are never split). Search: ``trials`` configurations
drawn with a seeded RNG from the space in assets_config (epochs and decoder filters and input size
by choice, learning rate log-uniform, dropout uniform, freeze encoder by choice); a configuration's
score is the mean over folds of the mean bone IoU (femur, tibia) on the validation fold.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from .config import Sample, TrainConfig
from .predict import evaluate
from .train import train_model


def loso_folds(subject_of: dict[str, str]) -> list[tuple[str, list[str], list[str]]]:
    """[(held-out subject, train sessions, validation sessions)] for {session: subject}."""
    subjects = sorted(set(subject_of.values()))
    if len(subjects) < 2:
        raise InputError(f"leave-one-subject-out needs at least 2 training subjects, got {len(subjects)}")
    folds = []
    for held in subjects:
        val = sorted(s for s, sub in subject_of.items() if sub == held)
        train = sorted(s for s, sub in subject_of.items() if sub != held)
        folds.append((held, train, val))
    return folds


def sample_configs(space, trials: int, seed: int, base: dict, **fixed) -> list[TrainConfig]:
    """``trials`` TrainConfigs from the search space (a SearchSpace model or a dict); ``fixed``
    fields (e.g. ``head="sigmoid", num_classes=1``) are set on every one."""
    sp = space.model_dump() if hasattr(space, "model_dump") else dict(space)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(trials):
        lo, hi = sp["learning_rate"]
        d_lo, d_hi = sp["dropout"]
        size = sp["input_size"][int(rng.integers(len(sp["input_size"])))]
        out.append(TrainConfig(
            epochs=int(rng.choice(sp["epochs"])),
            learning_rate=float(math.exp(rng.uniform(math.log(lo), math.log(hi)))) if hi > lo else float(lo),
            dropout=float(rng.uniform(d_lo, d_hi)),
            freeze_encoder=bool(rng.choice(sp["freeze_encoder"])),
            decoder_filters=int(rng.choice(sp["decoder_filters"])),
            input_size=(int(size[0]), int(size[1])), **base, **fixed))
    return out


def run_search(samples: dict[str, list[Sample]], subject_of: dict[str, str], configs: list[TrainConfig], *,
               vgg11_weights: str | None = None, device: str = "auto", log=print):
    """Train and validate every configuration on every fold; one row per trial and fold."""
    import pandas as pd

    rows = []
    folds = loso_folds(subject_of)
    for t, cfg in enumerate(configs):
        for held, train_s, val_s in folds:
            train = [x for s in train_s for x in samples[s]]
            val = [x for s in val_s for x in samples[s]]
            log(f"trial {t + 1}/{len(configs)} fold {held}: {len(train)} train / {len(val)} validation frames")
            res = train_model(train, cfg, vgg11_weights=vgg11_weights, device=device,
                              log=lambda m: log(f"trial {t + 1} fold {held}: {m}") if "step" not in m else None)
            metrics = evaluate(res.model, val, cfg)
            rows.append({"trial": t + 1, "fold": held, **_config_columns(cfg), **metrics,
                         "final_loss": res.history[-1]["loss"], "train_seconds": res.seconds})
    return pd.DataFrame(rows)


def _config_columns(cfg: TrainConfig) -> dict:
    return {"epochs": cfg.epochs, "learning_rate": cfg.learning_rate, "dropout": cfg.dropout,
            "freeze_encoder": cfg.freeze_encoder, "decoder_filters": cfg.decoder_filters,
            "input_h": cfg.input_size[0], "input_w": cfg.input_size[1]}


def summarize_search(per_fold: "pd.DataFrame") -> "pd.DataFrame":  # noqa: F821
    """One row per trial (mean and spread over folds), best first: the thesis's Table 3.5."""
    keys = ["trial", "epochs", "learning_rate", "dropout", "freeze_encoder", "decoder_filters", "input_h", "input_w"]
    g = per_fold.groupby(keys, as_index=False).agg(
        bone_iou_mean=("bone_iou_mean", "mean"), bone_iou_std=("bone_iou_mean", "std"),
        femur_iou=("femur_iou_median", "mean"), tibia_iou=("tibia_iou_median", "mean"),
        folds=("fold", "count"), train_seconds=("train_seconds", "sum"))
    return g.sort_values("bone_iou_mean", ascending=False, na_position="last").reset_index(drop=True)


def best_config(summary: "pd.DataFrame", base: dict) -> TrainConfig:  # noqa: F821
    r = summary.iloc[0]
    return TrainConfig(epochs=int(r.epochs), learning_rate=float(r.learning_rate), dropout=float(r.dropout),
                       freeze_encoder=bool(r.freeze_encoder), decoder_filters=int(r.decoder_filters),
                       input_size=(int(r.input_h), int(r.input_w)), **base)


def spread_pick(candidates: list[int], k: int) -> list[int]:
    """``k`` of the sorted ``candidates`` spread evenly over time (first and last included)."""
    c = sorted(candidates)
    if k >= len(c):
        return c
    idx = np.unique(np.round(np.linspace(0, len(c) - 1, k)).astype(int))
    return [c[i] for i in idx]


def split_for_propagation(labelled: list[int], k: int, holdout_every: int) -> tuple[list[int], list[int]]:
    """(training frames, held-out frames) among a session's labelled frames: every
    ``holdout_every``-th labelled frame is held out for the agreement report (at least one when
    there are two or more), then ``k`` of the rest are picked spread over time."""
    c = sorted(labelled)
    if len(c) < 2 or holdout_every <= 0:
        return spread_pick(c, k), []
    held = c[holdout_every // 2::holdout_every] or [c[len(c) // 2]]
    rest = [f for f in c if f not in set(held)]
    return spread_pick(rest, k), held
