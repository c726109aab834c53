"""Evaluation protocol (DESIGN §8): IoU per class summed over the whole set, mIoU the mean of the three."""

from evaluation.metrics import IoUAccumulator

__all__ = ["IoUAccumulator"]
