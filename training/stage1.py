"""Stage 1 (paper §4): train a base model (encoder + decoder, no fusion) on single frames of the train split."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from nmp.contract.scene import CLASSES
from nmp.model import CheckpointMeta, MapLoss, NMPModel, load_checkpoint, save_checkpoint
from nmp.training.config import BaseModelSpec, ExperimentConfig, LossSpec
from nmp.training.data import FrameRef, SimDataset, TrainingSet, batches, collate, load_frame
from nmp.training.progress import bar
from nmp.training.sources import dataset_digest, training_digest
from nmp.training.state import Run, epoch_rng, seed_everything, warmup_cosine

__all__ = ["FUSION_FIELDS", "class_weights", "make_loss", "train_stage1"]

FUSION_FIELDS = frozenset(
    {
        "use_pe",
        "use_c2p",
        "fusion",
        "ma_alpha",
        "c2p_dim",
        "c2p_heads",
        "c2p_window",
        "gru_separable",
        "empty_state",
        "prior_gate",
    }
)
"""Fields of :class:`model.NMPConfig` that only the fusion (stage 2) reads."""


def class_weights(dataset: SimDataset, refs: Sequence[FrameRef], spec: LossSpec, *, sample: int = 200) -> list[float]:
    """Per-class loss weights: the configured ones, or ``(f_mean / f_k) ** power`` normalised to mean 1."""
    if spec.class_weight != "auto":
        return [float(w) for w in spec.class_weight]
    picks = np.linspace(0, len(refs) - 1, min(sample, len(refs))).round().astype(int)
    on = np.zeros(len(CLASSES))
    total = 0
    for k in picks:
        gt = dataset.gt(refs[k])
        on += gt.reshape(len(CLASSES), -1).sum(axis=1)
        total += gt[0].size
    freq = np.maximum(on / max(total, 1), 1e-4)
    w = (freq.mean() / freq) ** spec.class_weight_power
    return [round(float(v), 4) for v in w / w.mean()]


def make_loss(spec: LossSpec, weights: Sequence[float]) -> MapLoss:
    return MapLoss(pos_weight=spec.pos_weight, class_weight=weights, focal_gamma=spec.focal_gamma)


def stage1_settings(config: ExperimentConfig, base: BaseModelSpec) -> dict:
    """What a stage-1 run depends on (a changed value makes an existing run stale)."""
    return {
        "seed": config.seed,
        "data": str(config.data.path),
        **({"train_also": [str(d.path) for d in config.train_also]} if config.train_also else {}),
        # The code: a model or training change retrains (``Run`` sets the old weights aside), and a renderer change
        # renders a generated dataset again, so a run trained on the old one is stale too.
        "code": training_digest(),
        "data_code": dataset_digest() if any(d.generate for d in (config.data, *config.train_also)) else None,
        # The base model alone: fusion fields and new fields at their defaults do not make a stage-1 run stale,
        # so every fusion ablation and stage-2 seed shares one stage 1.
        "model": config.model.nmp_config(base, "baseline").model_dump(
            mode="json", exclude=FUSION_FIELDS, exclude_defaults=True
        ),
        "loss": config.loss.model_dump(mode="json"),
        "stage1": config.stage1.model_dump(mode="json"),
    }


def train_stage1(config: ExperimentConfig, base: BaseModelSpec, *, progress: bool = True) -> Path:
    """Train (or resume, or skip when finished) the base model ``base``; returns its checkpoint path."""
    spec = config.stage1
    run = Run(config.run_dir(base.name, "stage1"), f"{base.name}-stage1", stage1_settings(config, base))
    if run.done:
        run.log.info("stage 1 of %s already complete: %s", base.name, run.model_path)
        return run.model_path
    seed_everything(config.seed)
    dataset = training_set(config)
    dataset.check_gt_grid(config.model.nmp_config(base, "baseline").gt_bev)
    refs = dataset.frames(dataset.scenes("train"))
    per_epoch = min(len(refs), spec.frames_per_epoch or len(refs))
    weights = class_weights(dataset, refs, config.loss)
    model = NMPModel(config.model.nmp_config(base, "baseline"))
    loss_fn = make_loss(config.loss, weights)
    optimizer = torch.optim.AdamW(model.parameters(), lr=spec.lr, weight_decay=spec.weight_decay)
    steps_per_epoch = -(-per_epoch // spec.batch_size)
    scheduler = warmup_cosine(optimizer, spec.warmup_steps, spec.epochs * steps_per_epoch)
    start, history = run.resume(model, optimizer, scheduler)
    run.log.info(
        "stage 1 %s: encoder %s, %d train frames from %d scenes, %d per epoch, %d epochs × %d steps, class weights %s",
        base.name,
        base.encoder,
        len(refs),
        len(dataset.scenes("train")),
        per_epoch,
        spec.epochs,
        steps_per_epoch,
        weights,
    )
    for epoch in range(start, spec.epochs):
        rng = epoch_rng(config.seed, epoch, stream=1)
        order = [refs[k] for k in rng.permutation(len(refs))[:per_epoch]]
        model.train()
        t0, losses = time.perf_counter(), []
        with bar(total=len(order), desc=f"{base.name} stage 1 epoch {epoch + 1}/{spec.epochs}", enabled=progress) as pb:
            for chunk in batches(order, spec.batch_size):
                images, intrinsics, sensor2ego, image_size, gt = collate([load_frame(dataset, r) for r in chunk])
                out = model(images, intrinsics, sensor2ego, image_size=image_size)
                loss = loss_fn(out.logits, gt)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), spec.grad_clip)
                optimizer.step()
                scheduler.step()
                losses.append(loss.item())
                pb.update(len(chunk))
                pb.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
        seconds = time.perf_counter() - t0
        history[str(epoch)] = {"loss": float(np.mean(losses)), "seconds": round(seconds, 1)}
        run.log.info("epoch %d/%d: loss %.4f, %.1f s", epoch + 1, spec.epochs, np.mean(losses), seconds)
        run.end_epoch(epoch, model, optimizer, scheduler, history)
    meta = CheckpointMeta(
        trained=True,
        description=f"{base.name} base model (stage 1, no prior): {config.name} config, data {'+'.join(dataset.names)}",
        extra={
            "stage": 1,
            "experiment": config.name,
            "base": base.name,
            "dataset": dataset.manifest.get("map_id"),
            "datasets": [dataset.map_id, *(d.map_id for d in dataset.also.values())],
            "train_frames": len(refs),
            "epochs": spec.epochs,
            "class_weight": weights,
            "history": history,
        },
    )
    save_checkpoint(run.model_path, model.eval(), meta=meta)
    run.log.info("stage 1 %s done: %s", base.name, run.model_path)
    return run.model_path


def training_set(config: ExperimentConfig) -> TrainingSet:
    """The train areas of ``[data]`` and every ``[[train_also]]`` dataset, as one."""
    return TrainingSet(config.data.path, [(d.name, d.path) for d in config.train_also])


def load_stage1(config: ExperimentConfig, base: BaseModelSpec) -> NMPModel:
    return load_checkpoint(config.run_dir(base.name, "stage1") / "model.pt").model
