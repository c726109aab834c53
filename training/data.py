"""Readers over the ``nmp-sim dataset`` layout: scenes, splits, frames as model inputs, GT masks.

``splits.json`` (see :mod:`sim.dataset`) gives ``train`` (train areas), ``test_prior`` (the first
traversal of each test area: replayed to build the prior, not scored) and ``test`` (the later
traversals of test areas, scored), each in chronological order.  ``manifest.json`` says which
area and traversal (0 = the first in time) each scene is.  Everything else comes from the scene
files through :mod:`contract.scene`, exactly as the client reads them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from nmp.contract.geometry import BevSpec, Pose
from nmp.contract.scene import LoadedScene, load_gt, load_scene
from nmp.sim.localization import PoseError, perturb_poses, traversal_rng

__all__ = ["FrameInputs", "FrameRef", "SimDataset", "TrainingSet", "believed_poses", "collate", "load_frame"]


@dataclass(frozen=True)
class FrameRef:
    """One keyframe of one traversal; ``traversal`` counts the area's earlier drives (0 = first)."""

    scene: str
    index: int
    area: str
    traversal: int
    weather: str
    timestamp: float


@dataclass(frozen=True)
class FrameInputs:
    """One frame as the model takes it (no batch dimension) plus its GT and pose."""

    images: torch.Tensor  # N × 3 × h × w float in [0, 1]
    intrinsics: torch.Tensor  # N × 3 × 3, pixels of the original image
    sensor2ego: torch.Tensor  # N × 4 × 4
    image_size: torch.Tensor  # N × 2 original (width, height)
    gt: np.ndarray  # 3 × 2H × 2W bool (divider, crossing, boundary)
    pose: Pose


class SimDataset:
    """A dataset folder: ``splits.json``, ``manifest.json`` and the scenes they name."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        try:
            self.splits: dict = json.loads((self.root / "splits.json").read_text())
            self.manifest: dict = json.loads((self.root / "manifest.json").read_text())
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"{self.root}: not an nmp-sim dataset folder ({exc.filename} missing)") from None
        self._records = {r["scene"]: r for r in self.manifest["traversals"]}
        self._scenes: dict[str, LoadedScene] = {}

    @property
    def map_id(self) -> str:
        return self.manifest["map_id"]

    def map_id_of(self, ref: FrameRef) -> str:
        """The map a frame's prior lives in (one dataset: its own; :class:`TrainingSet`: the frame's dataset's)."""
        return self.map_id

    def record(self, scene: str) -> dict:
        """The manifest entry of a scene: area, split, traversal, start_time, weather, frames."""
        return self._records[scene]

    def scene(self, rel: str) -> LoadedScene:
        if rel not in self._scenes:
            self._scenes[rel] = load_scene(self.root / rel, check_files=False)
        return self._scenes[rel]

    def scenes(self, split: str) -> list[str]:
        """Scene paths of ``split`` (``train``, ``test_prior``, ``test``, ``chronological``), in time order."""
        if split not in self.splits or not isinstance(self.splits[split], list):
            raise KeyError(f"{self.root}/splits.json has no scene list {split!r}")
        return list(self.splits[split])

    def eval_scenes(self, areas: str = "test") -> tuple[list[str], set[str]]:
        """Scenes to replay in time order and the subset to score.

        ``areas="test"``: the geography split's test areas (``test_prior`` replayed, ``test`` scored).
        ``areas="all"``: every area of a held-out dataset; each area's first traversal builds the prior.
        """
        if areas == "test":
            scored = set(self.scenes("test"))
            replay = scored | set(self.scenes("test_prior"))
        else:
            replay = set(self.scenes("chronological"))
            scored = {s for s in replay if self.record(s)["traversal"] > 0}
        return [s for s in self.scenes("chronological") if s in replay], scored

    def frames(self, scenes: Sequence[str]) -> list[FrameRef]:
        """Every keyframe of ``scenes``, scene by scene in the order given."""
        out = []
        for rel in scenes:
            rec = self.record(rel)
            for k, frame in enumerate(self.scene(rel).scene.frames):
                out.append(FrameRef(rel, k, rec["area"], rec["traversal"], frame.weather, frame.timestamp))
        return out

    def streams(self, scenes: Sequence[str]) -> list[list[FrameRef]]:
        """Per area, the frames of its traversals in time order: the sequences stage 2 drives."""
        by_area: dict[str, list[str]] = {}
        for rel in sorted(scenes, key=lambda s: self.record(s)["start_time"]):
            by_area.setdefault(self.record(rel)["area"], []).append(rel)
        return [self.frames(rels) for _, rels in sorted(by_area.items())]

    def gt(self, ref: FrameRef) -> np.ndarray:
        """``3×2H×2W`` bool GT masks of a frame (no images loaded)."""
        loaded = self.scene(ref.scene)
        path = loaded.gt_path(loaded.scene.frames[ref.index])
        if path is None:
            raise ValueError(f"{loaded.root / 'scene.json'}: frames[{ref.index}] has no GT; training needs it")
        return load_gt(path)

    def check_gt_grid(self, bev: BevSpec) -> None:
        """Refuse a model whose decoder grid is not this dataset's GT raster (another range or resolution)."""
        scene = self.scene(self.scenes("chronological")[0]).scene
        have = (*scene.bev_x_range, *scene.bev_y_range, scene.gt_resolution_m)
        want = (*bev.x_range, *bev.y_range, bev.resolution_m)
        if not np.allclose(have, want):
            raise ValueError(
                f"{self.root}: its GT covers x {have[0]:g}..{have[1]:g} m, y {have[2]:g}..{have[3]:g} m at "
                f"{have[4]:g} m; the model decodes x {want[0]:g}..{want[1]:g}, y {want[2]:g}..{want[3]:g} at "
                f"{want[4]:g} m: render the data at the model's range (gt_range) or change the model's BEV"
            )

    @property
    def changes(self) -> dict[str, dict]:
        """Area → the change of its road (sim.changes; manifest ``changes``): kind, from which traversal, where."""
        return {c["area"]: c for c in self.manifest.get("changes", [])}

    def changed(self, ref: FrameRef) -> np.ndarray | None:
        """``3×2H×2W`` bool: the GT cells a change of the world altered in this frame (None: no change recorded)."""
        loaded = self.scene(ref.scene)
        path = loaded.changed_path(loaded.scene.frames[ref.index])
        return None if path is None else load_gt(path)

    @cached_property
    def image_hw(self) -> tuple[int, int]:
        cam = self.scene(self.scenes("chronological")[0]).scene.cameras[0]
        return cam.height, cam.width


def believed_poses(
    true_pose: Callable[[FrameRef], Pose], refs: Sequence[FrameRef], error: PoseError, seed: int
) -> dict[FrameRef, Pose]:
    """The pose each frame *believes* (:mod:`sim.localization`), one error draw per traversal and ``seed``.

    What reads and writes the prior; images and GT stay at the true pose (``true_pose``).
    """
    by_scene: dict[str, list[FrameRef]] = {}
    for ref in refs:
        by_scene.setdefault(ref.scene, []).append(ref)
    out: dict[FrameRef, Pose] = {}
    for scene, frames in by_scene.items():
        frames = sorted(frames, key=lambda r: r.index)
        poses = perturb_poses(
            [true_pose(r) for r in frames], [r.timestamp for r in frames], error, traversal_rng(seed, scene)
        )
        out.update(zip(frames, poses, strict=True))
    return out


def _load_rgb(path: Path, hw: tuple[int, int] | None) -> np.ndarray:
    with Image.open(path) as im:
        im = im.convert("RGB")
        if hw is not None and (im.height, im.width) != tuple(hw):
            im = im.resize((hw[1], hw[0]), Image.BILINEAR)
        return np.asarray(im)


def load_frame(dataset: SimDataset, ref: FrameRef, *, image_hw: tuple[int, int] | None = None) -> FrameInputs:
    """Images (optionally resized to ``image_hw``; intrinsics stay in original pixels), calibration, GT, pose."""
    loaded = dataset.scene(ref.scene)
    frame = loaded.scene.frames[ref.index]
    cams = loaded.scene.cameras
    images = np.stack([_load_rgb(loaded.image_path(frame, c.name), image_hw) for c in cams])
    return FrameInputs(
        images=torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0),
        intrinsics=torch.tensor([c.intrinsics for c in cams], dtype=torch.float32),
        sensor2ego=torch.tensor([c.sensor2ego for c in cams], dtype=torch.float32),
        image_size=torch.tensor([[c.width, c.height] for c in cams], dtype=torch.float32),
        gt=dataset.gt(ref),
        pose=frame.pose(),
    )


def collate(
    frames: Sequence[FrameInputs],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stack frames into ``(images, intrinsics, sensor2ego, image_size, gt)`` with a batch dimension."""
    return (
        torch.stack([f.images for f in frames]),
        torch.stack([f.intrinsics for f in frames]),
        torch.stack([f.sensor2ego for f in frames]),
        torch.stack([f.image_size for f in frames]),
        torch.from_numpy(np.stack([f.gt for f in frames])),
    )


def batches(items: Sequence, size: int) -> Iterator[list]:
    for k in range(0, len(items), size):
        yield list(items[k : k + size])


class TrainingSet(SimDataset):
    """Several datasets' train splits as one: the main dataset's scenes by their own names, each further
    dataset's as ``<name>::<scene>`` (and its areas as ``<name>::<area>``), so frames, streams, GT and the
    prior's map id route to the dataset a frame came from.  One main dataset alone is that dataset unchanged."""

    SEP = "::"

    def __init__(self, main: str | Path, also: Sequence[tuple[str, str | Path]] = ()) -> None:
        super().__init__(main)
        self.also = {name: SimDataset(root) for name, root in also}
        if len(self.also) != len(also) or any(self.SEP in name for name in self.also):
            raise ValueError(f"training datasets need unique names without {self.SEP!r}: {[n for n, _ in also]}")
        for name, ds in self.also.items():
            if ds.map_id == self.map_id or ds.image_hw != self.image_hw:
                raise ValueError(
                    f"{ds.root}: trains with {self.root} only as another map ({ds.map_id}) at the same image size"
                )
            for rec in ds.manifest["traversals"]:
                self._records[f"{name}{self.SEP}{rec['scene']}"] = {**rec, "area": f"{name}{self.SEP}{rec['area']}"}

    def _route(self, rel: str) -> tuple[SimDataset, str]:
        name, sep, inner = rel.partition(self.SEP)
        return (self.also[name], inner) if sep else (self, rel)

    def scene(self, rel: str) -> LoadedScene:
        ds, inner = self._route(rel)
        return SimDataset.scene(ds, inner)

    def scenes(self, split: str) -> list[str]:
        """Every dataset's scenes of ``split``: the main's, then each further one's (prefixed)."""
        out = SimDataset.scenes(self, split)
        for name, ds in self.also.items():
            out += [f"{name}{self.SEP}{s}" for s in ds.scenes(split)]
        return out

    def map_id_of(self, ref: FrameRef) -> str:
        ds, _ = self._route(ref.scene)
        return ds.map_id

    def check_gt_grid(self, bev: BevSpec) -> None:
        for ds in (self, *self.also.values()):
            SimDataset.check_gt_grid(ds, bev)

    @property
    def names(self) -> list[str]:
        """Every dataset's folder name, the main's first: what the training data is."""
        return [self.root.name, *(ds.root.name for ds in self.also.values())]
