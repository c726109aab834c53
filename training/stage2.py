"""Stage 2 (paper §4): freeze the encoder, train PE + C2P + ConvGRU + decoder on multi-traversal sequences.

Each epoch starts from the empty global prior.  ``streams`` areas are driven side by side: a
batch is the next frame of each, in the time order of that area's traversals, so a frame of
traversal ``k`` reads the prior that traversals ``0..k-1`` (and its own earlier frames) wrote.
Per frame: ``p_{t-1}`` = read the global prior at the pose (contract geometry, float16 tiles,
exactly as the client does), ``p_t = fuse(o, p_{t-1})``, loss on ``decode(p_t)`` over the whole
BEV, then ``p_t`` is written back *detached* (no gradient through time, as in the paper).
``o`` comes from a cache of the frozen encoder's features.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from nmp.contract.geometry import GridSpec
from nmp.model import CheckpointMeta, NMPModel, load_checkpoint, save_checkpoint
from nmp.training.config import BaseModelSpec, ExperimentConfig
from nmp.training.data import FrameRef, believed_poses
from nmp.training.features import FeatureCache
from nmp.training.prior import GlobalPrior
from nmp.training.progress import bar
from nmp.training.stage1 import make_loss, stage1_settings, training_set
from nmp.training.state import Run, epoch_rng, seed_everything, warmup_cosine

__all__ = [
    "TILE_CELLS",
    "blind_scenes",
    "block_dropout",
    "lockstep",
    "nmp_from_base",
    "stale_prior",
    "stage2_name",
    "stage2_settings",
    "train_stage2",
]

TILE_CELLS = 128
"""Tile side of the in-memory prior: the tile server's default tile size."""


def lockstep(streams: Sequence[Sequence[FrameRef]], width: int) -> Iterator[list[FrameRef]]:
    """Drive ``width`` streams side by side; a finished stream's slot takes the next waiting stream."""
    waiting = deque(streams)
    slots: list[Iterator[FrameRef]] = []
    while waiting and len(slots) < width:
        slots.append(iter(waiting.popleft()))
    while slots:
        step, alive = [], []
        for it in slots:
            ref = next(it, None)
            while ref is None and waiting:
                it = iter(waiting.popleft())
                ref = next(it, None)
            if ref is not None:
                step.append(ref)
                alive.append(it)
        slots = alive
        if step:
            yield step


def block_dropout(current: torch.Tensor, fraction: float, block: int, generator: torch.Generator) -> torch.Tensor:
    """Zero a random ``fraction`` of ``block × block`` cell blocks of ``B×C×H×W`` features (a blinded view)."""
    if fraction <= 0:
        return current
    b, _, h, w = current.shape
    gh, gw = -(-h // block), -(-w // block)
    keep = (torch.rand(b, 1, gh, gw, generator=generator) >= fraction).to(current.dtype)
    keep = keep.repeat_interleave(block, dim=2).repeat_interleave(block, dim=3)[..., :h, :w]
    return current * keep


def stale_prior(
    prior: torch.Tensor, current: torch.Tensor, fraction: float, block: int, generator: torch.Generator
) -> torch.Tensor:
    """Give a random ``fraction`` of ``block × block`` blocks of each frame's prior another frame's prior there.

    The streams of a batch drive different areas, so the other prior holds another road: in those blocks the
    map disagrees with what the cameras see, as it does after the road changed. Only blocks the cameras see
    (``current`` not all zero) turn stale: where nothing is observed, nothing could tell the map is wrong.
    """
    b, _, h, w = prior.shape
    if fraction <= 0 or b < 2:
        return prior
    gh, gw = -(-h // block), -(-w // block)
    stale = (torch.rand(b, 1, gh, gw, generator=generator) < fraction).to(prior.dtype)
    stale = stale.repeat_interleave(block, dim=2).repeat_interleave(block, dim=3)[..., :h, :w]
    stale = stale * (current.abs().sum(dim=1, keepdim=True) > 0).to(prior.dtype)
    return prior * (1 - stale) + prior.roll(1, dims=0) * stale


def nmp_from_base(
    config: ExperimentConfig, base: BaseModelSpec, base_model: NMPModel, *, init_decoder: bool, preset: str
) -> NMPModel:
    """The stage-2 model: the base model's encoder (frozen) and, optionally, its decoder as the start."""
    model = NMPModel(config.model.nmp_config(base, preset))
    model.encoder.load_state_dict(base_model.encoder.state_dict(), strict=True)
    if init_decoder:
        model.decoder.load_state_dict(base_model.decoder.state_dict(), strict=True)
    model.freeze_base_encoder()
    return model


def feature_folder(config: ExperimentConfig, base: str, data: str, part: str) -> Path:
    return config.out_dir / "features" / base / data / part


def stage2_name(config: ExperimentConfig, preset: str | None = None, seed: int | None = None) -> str:
    """Run folder name of a stage-2 run: ``stage2`` for the config's own preset and seed, else with both."""
    preset = preset or config.model.nmp_preset
    seed = config.seed if seed is None else seed
    return "stage2" if (preset, seed) == (config.model.nmp_preset, config.seed) else f"stage2-{preset}-s{seed}"


def blind_scenes(scenes: Sequence[str], fraction: float, rng: np.random.Generator) -> set[str]:
    """The traversals of one epoch driven without a prior: each independently with probability ``fraction``."""
    return {s for s in scenes if rng.random() < fraction}


def stage2_settings(config: ExperimentConfig, base: BaseModelSpec, preset: str, seed: int) -> dict:
    """What a stage-2 run depends on (a changed value makes an existing run stale)."""
    return {
        **stage1_settings(config, base),
        "model": config.model.nmp_config(base, preset).model_dump(mode="json"),
        "stage2": config.stage2.model_dump(mode="json"),
        "stage2_seed": seed,
    }


def train_stage2(
    config: ExperimentConfig,
    base: BaseModelSpec,
    *,
    preset: str | None = None,
    seed: int | None = None,
    progress: bool = True,
    baseline_path: Path | None = None,
) -> Path:
    """Train (or resume, or skip when finished) a stage-2 model on top of ``base``'s frozen encoder.

    ``preset`` (default ``config.model.nmp_preset``) picks the fusion; ``"baseline"`` is the matched
    baseline: the same epochs, block dropout, data and decoder fine-tuning with the fusion off.
    ``seed`` (default ``config.seed``) seeds stage 2 only: every seed shares one stage 1.
    ``baseline_path``: the matched baseline of ``seed`` a confidence-blend model builds on, where the caller has it
    (a variant shares its main config's, made with other prior-only settings); by default this config's is trained.
    """
    spec = config.stage2
    preset = preset or config.model.nmp_preset
    seed = config.seed if seed is None else seed
    name = stage2_name(config, preset, seed)
    run = Run(config.run_dir(base.name, name), f"{base.name}-{name}", stage2_settings(config, base, preset, seed))
    if run.done:
        run.log.info("%s of %s already complete: %s", name, base.name, run.model_path)
        return run.model_path
    baseline = None
    if config.model.nmp_config(base, preset).evidence:
        # Its output without a prior is the matched baseline's of the same seed: that run comes first.
        if baseline_path is None:
            baseline_path = train_stage2(config, base, preset="baseline", seed=seed, progress=progress)
        baseline = load_checkpoint(baseline_path).model
    seed_everything(seed)
    stage1 = load_checkpoint(config.run_dir(base.name, "stage1") / "model.pt")
    weights = stage1.meta.extra["class_weight"]
    model = nmp_from_base(config, base, stage1.model, init_decoder=spec.init_decoder_from_base, preset=preset)
    if baseline is not None:
        model.base_decoder.load_state_dict(baseline.decoder.state_dict(), strict=True)
        if spec.init_decoder_from_base:  # the fusion's decoder starts where the baseline's ended, not at stage 1's
            model.decoder.load_state_dict(baseline.decoder.state_dict(), strict=True)
    dataset = training_set(config)
    scenes = dataset.scenes("train")
    t0 = time.perf_counter()
    cache = FeatureCache.build(
        feature_folder(config, base.name, "+".join([config.data.name, *(d.name for d in config.train_also)]), "train"),
        model,
        dataset,
        dataset.frames(scenes),
        progress=progress,
        desc=f"{base.name} encoding train frames",
    )
    run.log.info("feature cache of %d train frames ready in %.1f s", len(cache), time.perf_counter() - t0)
    streams = dataset.streams(scenes)
    believed = believed_poses(cache.pose, dataset.frames(scenes), spec.pose_error, seed)
    cfg = model.config
    prior = GlobalPrior(GridSpec(cfg.bev.resolution_m, TILE_CELLS, model.prior_shape[0]), cfg.bev)
    loss_fn = make_loss(config.loss, weights)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=spec.lr, weight_decay=spec.weight_decay)
    steps_per_epoch = sum(1 for _ in lockstep(streams, spec.streams))
    scheduler = warmup_cosine(optimizer, spec.warmup_steps, spec.epochs * steps_per_epoch)
    start, history = run.resume(model, optimizer, scheduler)
    empty = np.zeros(model.prior_shape, dtype=np.float32)
    run.log.info(
        "stage 2 %s (%s, seed %d): %d areas, %d frames, %d streams side by side, %d steps/epoch, %d epochs",
        base.name,
        preset,
        seed,
        len(streams),
        len(cache),
        spec.streams,
        steps_per_epoch,
        spec.epochs,
    )
    for epoch in range(start, spec.epochs):
        rng = epoch_rng(seed, epoch, stream=2)
        gen = torch.Generator().manual_seed(int(rng.integers(2**31)))
        order = [streams[k] for k in rng.permutation(len(streams))]
        blind = blind_scenes(scenes, spec.prior_dropout, rng)
        prior.reset()
        model.train()
        t0 = time.perf_counter()
        losses: dict[str, list[float]] = {"first": [], "later": [], "blind": []}
        gates: list[float] = []
        with bar(total=len(cache), desc=f"{base.name} stage 2 epoch {epoch + 1}/{spec.epochs}", enabled=progress) as pb:
            for refs in lockstep(order, spec.streams):
                poses = [believed[r] for r in refs]
                current = torch.from_numpy(np.stack([cache.features(r) for r in refs]).astype(np.float32))
                current = block_dropout(current, spec.current_dropout, spec.dropout_block_cells, gen)
                read = [empty if r.scene in blind else prior.read(dataset.map_id_of(r), p) for r, p in zip(refs, poses)]
                before = torch.from_numpy(np.stack(read))
                if spec.stale_prior > 0 and cfg.uses_prior:  # a blind drive keeps its empty prior
                    mapped = torch.tensor([r.scene not in blind for r in refs]).view(-1, 1, 1, 1)
                    stale = stale_prior(before, current, spec.stale_prior, spec.dropout_block_cells, gen)
                    before = torch.where(mapped, stale, before)
                gt = torch.from_numpy(np.stack([cache.gt(r) for r in refs]))
                fused = model.fuse(current, before)
                logits, own = model.logits(current, fused)
                per_frame = torch.stack([loss_fn(logits[i : i + 1], gt[i : i + 1]) for i in range(len(refs))])
                loss = per_frame.mean()
                if own is not None:
                    # The fusion's own map is trained too: else the blend learns to lean on the baseline while the
                    # fusion is still poor, and then the fusion, seen only through a closed blend, never improves.
                    loss = loss + torch.stack([loss_fn(own[i : i + 1], gt[i : i + 1]) for i in range(len(refs))]).mean()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, spec.grad_clip)
                optimizer.step()
                scheduler.step()
                after = fused.prior_next.detach().numpy()
                for i, (ref, pose) in enumerate(zip(refs, poses)):
                    if ref.scene in blind:  # offline: nothing reaches the map
                        losses["blind"].append(per_frame[i].item())
                        continue
                    if cfg.uses_prior:
                        prior.write(dataset.map_id_of(ref), pose, after[i])
                    losses["first" if ref.traversal == 0 else "later"].append(per_frame[i].item())
                if fused.update_gate is not None:
                    gates.append(fused.update_gate.detach().mean().item())
                pb.update(len(refs))
                pb.set_postfix(loss=f"{loss.item():.4f}", tiles=len(prior))
        seconds = time.perf_counter() - t0
        stats = {
            "loss": float(np.mean(losses["first"] + losses["later"] + losses["blind"])),
            "loss_first_traversal": float(np.mean(losses["first"])) if losses["first"] else None,
            "loss_later_traversals": float(np.mean(losses["later"])) if losses["later"] else None,
            "loss_blind": float(np.mean(losses["blind"])) if losses["blind"] else None,
            "blind_traversals": len(blind),
            "mean_update_gate": float(np.mean(gates)) if gates else None,
            "prior_tiles": len(prior),
            "seconds": round(seconds, 1),
        }
        history[str(epoch)] = stats
        run.log.info("epoch %d/%d: %s", epoch + 1, spec.epochs, stats)
        run.end_epoch(epoch, model, optimizer, scheduler, history)
    meta = CheckpointMeta(
        trained=True,
        description=(
            f"{base.name} base model, stage 2 ({preset}, seed {seed}) on a frozen encoder: "
            f"{config.name} config, data {'+'.join(dataset.names)}"
        ),
        extra={
            "stage": 2,
            "experiment": config.name,
            "base": base.name,
            "preset": preset,
            "seed": seed,
            "train_frames": len(cache),
            "epochs": spec.epochs,
            "class_weight": weights,
            "history": history,
        },
    )
    save_checkpoint(run.model_path, model.eval(), meta=meta)
    run.log.info("%s %s done: %s", name, base.name, run.model_path)
    return run.model_path
