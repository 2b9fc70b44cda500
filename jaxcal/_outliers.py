"""Gross outliers: a mislabeled point, a misread touch, a reflector seen through a reflection.

A configuration is a gross outlier when its residual size exceeds OUTLIER_RATIO x the median
size of its data set's other configurations (and OUTLIER_FLOOR, in the rows' units). 8 x the
median is 5.4 sigma for a plane distance (median |r| = 0.674 sigma) and 12 sigma for a 3-D
point (median chi_3 = 1.54 sigma): Gaussian noise never gets there. At most
OUTLIER_MAX_SHARE of a data set's configurations are outliers, and each point / plane keeps
at least OUTLIER_LABEL_KEEP of its own: beyond that the model (or the whole data set) is
wrong, not a few rows, and none is called an outlier.

`calibrate` rejects them and refits (`_calibrate`); `validate` names them without changing
its figures (`_validate`). For point data the size is taken about the group's coordinate-wise
median (`sizes_about_medians`): a row recorded under another point's id drags the group's
mean towards it, and every row then looks off by a share of the gap.
"""

from __future__ import annotations

import numpy as np

OUTLIER_POLICIES = ("reject", "keep")
OUTLIER_RATIO = 8.0
OUTLIER_FLOOR = 1e-6
OUTLIER_MAX_SHARE = 0.1
OUTLIER_LABEL_KEEP = 3
# Configurations beyond TRIAL_RATIO x the median go on trial: refitted without them, they are
# outliers if they then stand beyond OUTLIER_RATIO x the new median (`_calibrate`). 5 x is
# 3.4 sigma for a plane distance (a trial refit for one touch in 1,500 of Gaussian noise; at
# 4 x, one in 150 and a wasted refit on most touch files); two position rows 20 mm off among
# 36 IRB 120 configurations sit at 6.6-6.8 x after the fit they bend.
TRIAL_RATIO = 5.0


def gross_outliers(terms, sizes, kept_masks, ratio: float = OUTLIER_RATIO):
    """Per term, a mask of its gross outliers among its configurations' ``sizes`` (beyond
    ``ratio`` x the median taken over ``kept_masks`` and configurations of positive weight);
    and per term that median."""
    masks, medians = [], []
    for term, size, keep in zip(terms, sizes, kept_masks, strict=True):
        weighted = np.asarray(term.weight) > 0
        counted = keep & weighted
        median = float(np.median(size[counted])) if counted.any() else 0.0
        out = weighted & (size > max(ratio * median, OUTLIER_FLOOR))
        labels = np.asarray(term.labels)
        for label in np.unique(labels):
            own = labels == label
            if np.count_nonzero(own & ~out) < min(OUTLIER_LABEL_KEEP, np.count_nonzero(own)):
                out[own] = False
        if np.count_nonzero(out) > OUTLIER_MAX_SHARE * term.n_configs:
            out[:] = False
        masks.append(out)
        medians.append(median)
    return masks, medians


def configuration_size(size, rotation) -> np.ndarray:
    """One size per configuration from `configuration_sizes`' parts: for pose data the
    position and orientation errors together, as their rows are; otherwise the size."""
    size = np.asarray(size)
    return size if rotation is None else np.hypot(size, np.asarray(rotation))


def outliers_among_all(terms, sizes):
    """`gross_outliers` with every configuration counted in the median."""
    return gross_outliers(terms, sizes, [np.ones(t.n_configs, dtype=bool) for t in terms])


def sizes_about_medians(term, points: np.ndarray) -> np.ndarray:
    """Point data: each configuration's distance from its group's coordinate-wise median of
    ``points`` ((n_configs, 3): terminal points, or the same less any per-group constant)."""
    labels = np.asarray(term.labels)
    centred = np.empty_like(points)
    for label in np.unique(labels):
        own = labels == label
        centred[own] = points[own] - np.median(points[own], axis=0)
    return np.linalg.norm(centred, axis=1)
