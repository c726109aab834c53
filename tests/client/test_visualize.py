"""The prior panel: a PCA basis fitted once per map, so a colour means the same features in every frame and drive."""

from __future__ import annotations

import numpy as np

from nmp.client.visualize import MIN_FIT_CELLS, PriorBasis, PriorPainter


def _prior(seed: int, empty_cols: int = 10) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = (rng.normal(size=(8, 1)) * rng.normal(size=(1, 20 * 40))).reshape(8, 20, 40).astype(np.float32)
    p[:, :, :empty_cols] = 0.0  # never observed
    return p


def test_the_basis_is_fitted_once_and_colours_stay_put(tmp_path) -> None:
    painter = PriorPainter(tmp_path / "pca.npz")
    first = painter.picture(_prior(0))
    basis = painter.basis
    painter.picture(_prior(1))
    assert painter.basis is basis  # not refitted on a later frame
    assert (painter.picture(_prior(0)) == first).all()
    # empty cells are black, observed ones not (display rows are flipped, columns are not)
    assert not first[:, :10].any() and first[:, 10:].any()
    # a later drive reads the same basis from the cache folder
    again = PriorPainter(tmp_path / "pca.npz").picture(_prior(0))
    assert (again == first).all()


def test_no_basis_from_too_few_cells_and_another_width_is_refitted(tmp_path) -> None:
    p = np.zeros((8, 20, 40), np.float32)
    p[:, 0, : MIN_FIT_CELLS - 1] = 1.0
    assert PriorBasis.fit(p) is None
    assert not PriorPainter().picture(p).any()
    PriorPainter(tmp_path / "pca.npz").picture(_prior(0))
    assert PriorBasis.load(tmp_path / "pca.npz", channels=16) is None  # a model of another width
