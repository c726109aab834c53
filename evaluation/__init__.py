"""Evaluation protocol (HDMapNet's): IoU per class summed over the whole set, mIoU the mean of the three.

Vector output and its instance metric live in their own modules (they import scikit-image and
scipy, which the raster IoU does not need): :mod:`evaluation.vectors` (raster → polylines and
polygons, GeoJSON), :mod:`evaluation.vector_gt` (the world's vectors at a pose) and
:mod:`evaluation.vector_ap` (Chamfer-distance AP).
"""

from nmp.evaluation.metrics import ChangedCellsAccumulator, IoUAccumulator

__all__ = ["ChangedCellsAccumulator", "IoUAccumulator"]
