"""Cache of the frozen encoder's BEV features ``o`` per frame (float16 on disk), for stage 2 and evaluation.

The encoder is frozen after stage 1, so ``o`` of a frame never changes: computing it once turns
every stage-2 epoch into fusion + decoder work only.  Layout of a cache folder::

    features.f16    N × C × H × W float16 (numpy memmap, C-order)
    gt.npy          N × ⌈3·2H·2W / 8⌉ uint8 (np.packbits of the 3 × 2H × 2W masks)
    poses.npy       N × 3 float64 (x, y, yaw)
    index.json      the frame list, shapes and the encoder's weight digest (a stale cache is rebuilt)
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from nmp.contract.geometry import Pose
from nmp.model import NMPModel
from nmp.model.checkpoints import state_digest
from nmp.training.data import FrameRef, SimDataset, batches, collate, load_frame
from nmp.training.progress import bar

__all__ = ["FeatureCache", "encoder_digest"]


def encoder_digest(model: NMPModel) -> str:
    """SHA-256 of the encoder's weights and buffers: which frozen encoder made a cache."""
    return state_digest(model.encoder)


class FeatureCache:
    """Read side of a cache folder; build one with :meth:`build`."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        meta = json.loads((self.folder / "index.json").read_text())
        self.refs = [FrameRef(**r) for r in meta["frames"]]
        self.shape = tuple(meta["shape"])
        self.gt_shape = tuple(meta["gt_shape"])
        self.digest = meta["digest"]
        self._features = np.memmap(self.folder / "features.f16", dtype=np.float16, mode="r").reshape(
            len(self.refs), *self.shape
        )
        self._gt = np.load(self.folder / "gt.npy")
        self._poses = np.load(self.folder / "poses.npy")
        self._pos = {(r.scene, r.index): k for k, r in enumerate(self.refs)}

    def __len__(self) -> int:
        return len(self.refs)

    def position(self, ref: FrameRef) -> int:
        return self._pos[(ref.scene, ref.index)]

    def features(self, ref: FrameRef) -> np.ndarray:
        """``C×H×W`` float16 ``o`` of a frame."""
        return self._features[self.position(ref)]

    def gt(self, ref: FrameRef) -> np.ndarray:
        """``3×2H×2W`` bool GT of a frame."""
        bits = np.unpackbits(self._gt[self.position(ref)], count=int(np.prod(self.gt_shape)))
        return bits.reshape(self.gt_shape).astype(bool)

    def pose(self, ref: FrameRef) -> Pose:
        x, y, yaw = self._poses[self.position(ref)]
        return Pose(float(x), float(y), float(yaw))

    @classmethod
    def build(
        cls,
        folder: Path,
        model: NMPModel,
        dataset: SimDataset,
        refs: Sequence[FrameRef],
        *,
        batch_size: int = 4,
        progress: bool = True,
        desc: str = "encoding",
    ) -> FeatureCache:
        """Encode ``refs`` with ``model``'s encoder (in eval mode), or reuse a cache made by the same weights."""
        folder = Path(folder)
        digest = encoder_digest(model)
        frames = [asdict(r) for r in refs]
        index = folder / "index.json"
        if index.is_file():
            meta = json.loads(index.read_text())
            if meta.get("digest") == digest and meta.get("frames") == frames:
                return cls(folder)
        dataset.check_gt_grid(model.config.gt_bev)
        folder.mkdir(parents=True, exist_ok=True)
        index.unlink(missing_ok=True)  # written last: a half-built cache is never mistaken for a whole one
        shape = model.feature_shape
        gt_shape = (3, *model.config.gt_bev.shape)
        feats = np.memmap(folder / "features.f16", dtype=np.float16, mode="w+", shape=(len(refs), *shape))
        gt = np.zeros((len(refs), (int(np.prod(gt_shape)) + 7) // 8), dtype=np.uint8)
        poses = np.zeros((len(refs), 3), dtype=np.float64)
        was_training = model.training
        model.eval()
        pb = bar(total=len(refs), desc=desc, enabled=progress)
        k = 0
        with torch.inference_mode():
            for chunk in batches(list(refs), batch_size):
                inputs = [load_frame(dataset, r) for r in chunk]
                images, intrinsics, sensor2ego, image_size, masks = collate(inputs)
                o = model.encode(images, intrinsics, sensor2ego, image_size=image_size)
                n = len(chunk)
                feats[k : k + n] = o.numpy().astype(np.float16)
                gt[k : k + n] = np.packbits(masks.numpy().reshape(n, -1), axis=1)
                poses[k : k + n] = [(f.pose.x, f.pose.y, f.pose.yaw) for f in inputs]
                k += n
                pb.update(n)
        pb.close()
        model.train(was_training)
        feats.flush()
        del feats
        np.save(folder / "gt.npy", gt)
        np.save(folder / "poses.npy", poses)
        index.write_text(json.dumps({"digest": digest, "shape": shape, "gt_shape": gt_shape, "frames": frames}))
        return cls(folder)
