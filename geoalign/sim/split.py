"""The geographic train/eval split: one contiguous held-out rectangle."""

from __future__ import annotations

import numpy as np


def choose_eval_region(xy: np.ndarray, fraction: float, candidates: int = 15) -> np.ndarray:
    """A rectangle (4,2 corners, local frame) holding about ``fraction`` of the drive samples.

    The rectangle's area is ``fraction`` of the drives' bounding box; among candidate positions on
    a grid, the one whose share of samples is closest to ``fraction`` wins (deterministic).
    """
    lo, hi = xy.min(0), xy.max(0)
    size = (hi - lo) * np.sqrt(fraction)
    best, best_err = None, np.inf
    for fx in np.linspace(0, 1, candidates):
        for fy in np.linspace(0, 1, candidates):
            a = lo + (hi - lo - size) * np.array([fx, fy])
            inside = np.all((xy >= a) & (xy <= a + size), axis=1).mean()
            err = abs(inside - fraction)
            if err < best_err - 1e-9:
                best, best_err = a, err
    assert best is not None  # the first candidate's finite error always beats inf
    a, b = best, best + size
    return np.array([[a[0], a[1]], [b[0], a[1]], [b[0], b[1]], [a[0], b[1]]])
