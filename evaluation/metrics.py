"""HDMapNet-style IoU: intersection and union summed over every evaluated frame, per class.

A set's classes are the ones its GT holds: a class with no GT cell in the whole set has no IoU and is
left out of mIoU for every method alike, and the cells predicted as it are reported beside
(``false_positives_<class>``). Were the class set to follow the prediction too, one false-positive cell
would move a mean from two classes to three (a third of it), and methods on the same set would be
averaged over different classes.

:class:`ChangedCellsAccumulator` scores only the cells a change of the world altered (sim/changes.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nmp.contract.scene import CLASSES


@dataclass
class IoUAccumulator:
    """Add ``3 × H × W`` boolean prediction / GT pairs; read per-class IoU and mIoU (in percent)."""

    intersection: np.ndarray = field(default_factory=lambda: np.zeros(len(CLASSES), dtype=np.int64))
    union: np.ndarray = field(default_factory=lambda: np.zeros(len(CLASSES), dtype=np.int64))
    gt_cells: np.ndarray = field(default_factory=lambda: np.zeros(len(CLASSES), dtype=np.int64))
    predicted_cells: np.ndarray = field(default_factory=lambda: np.zeros(len(CLASSES), dtype=np.int64))
    frames: int = 0

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        if pred.shape != gt.shape:
            raise ValueError(f"prediction {pred.shape} and GT {gt.shape} differ in shape")
        pred, gt = pred.astype(bool), gt.astype(bool)
        self.intersection += (pred & gt).reshape(len(CLASSES), -1).sum(axis=1)
        self.union += (pred | gt).reshape(len(CLASSES), -1).sum(axis=1)
        self.gt_cells += gt.reshape(len(CLASSES), -1).sum(axis=1)
        self.predicted_cells += pred.reshape(len(CLASSES), -1).sum(axis=1)
        self.frames += 1

    def iou(self) -> dict[str, float]:
        """Per class; NaN for a class the GT never holds, whatever was predicted."""
        values = np.where(self.gt_cells > 0, 100.0 * self.intersection / np.maximum(self.union, 1), np.nan)
        return {name: float(v) for name, v in zip(CLASSES, values)}

    def miou(self) -> float:
        vals = [v for v in self.iou().values() if not np.isnan(v)]
        return float(np.mean(vals)) if vals else float("nan")

    def false_positives(self) -> dict[str, int]:
        """Cells predicted as each class the GT never holds: the error IoU cannot score."""
        return {name: int(n) for name, gt, n in zip(CLASSES, self.gt_cells, self.predicted_cells) if gt == 0}

    def summary(self) -> dict[str, float | int]:
        return {
            **{f"iou_{k}": v for k, v in self.iou().items()},
            "miou": self.miou(),
            **{f"false_positives_{k}": n for k, n in self.false_positives().items()},
            "frames": self.frames,
        }


@dataclass
class ChangedCellsAccumulator:
    """Scores on the GT cells a change of the world altered (``3 × H × W`` masks; docs/changing-world.md).

    IoU counted inside the changed cells only, and ``agreement``: the share of changed cells (every class)
    predicted as the new road — 0 % sees the old road everywhere it changed, 100 % the new one. A class
    only removed (a crossing taken away) holds no GT cell there, so IoU cannot score it: ``agreement``
    and ``false_positives_<class>`` (the old road still seen) do.
    """

    inside: IoUAccumulator = field(default_factory=IoUAccumulator)
    agreeing: int = 0
    cells: int = 0

    def add(self, pred: np.ndarray, gt: np.ndarray, changed: np.ndarray) -> bool:
        """Score one frame; False (nothing counted) when none of its cells changed."""
        changed = changed.astype(bool)
        if not changed.any():
            return False
        pred, gt = pred.astype(bool), gt.astype(bool)
        self.inside.add(pred & changed, gt & changed)
        self.agreeing += int((pred == gt)[changed].sum())
        self.cells += int(changed.sum())
        return True

    def summary(self) -> dict[str, float | int]:
        agreement = 100.0 * self.agreeing / self.cells if self.cells else float("nan")
        return {**self.inside.summary(), "agreement": round(agreement, 3), "cells": self.cells}
