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
# A point-data configuration beyond WRONG_ID_RATIO x the median from its own point's median
# and WRONG_ID_FACTOR x nearer another point's median was recorded under the other point's
# id. At the nominal robot its size is only a few times the median (the nominal's own errors
# spread every group), so the OUTLIER_RATIO bound misses it, and the first fit bends to it.
# Measured: MUKCa panda_7 `left`, six seatings in socket 1 filed under socket 0, at 5.8-6.6 x
# the nominal's 9 mm median and 3-7 mm from socket 1's median (52-59 mm from their own);
# every other row there within 2 x its median and 2.6 x nearer its own socket. Over all 25
# recordings of seven Pandas at the nominal robot no other row meets both conditions: sizes
# reach 5.3 x the median (panda_2 `mid_left`, twice as near its own socket as the other), and
# one row is 2.85 x nearer the other socket (panda_1_with_sensor `front`, whose ball sits
# 35 mm beyond nominal) at 2.0 x the median. A row of the right point needs both far out
# towards another point (a gap G away: more than G / 1.4 from its own) and 3 x the median,
# 4.6 sigma of a Gaussian 3-D spread.
WRONG_ID_RATIO = 3.0
WRONG_ID_FACTOR = 2.5


def gross_outliers(terms, sizes, kept_masks, ratio: float = OUTLIER_RATIO, also=None):
    """Per term, a mask of its gross outliers among its configurations' ``sizes`` (beyond
    ``ratio`` x the median taken over ``kept_masks`` and configurations of positive weight,
    or marked in ``also``: per term a mask, e.g. `filed_under_another_point`); and per term
    that median. The caps (each label keeps OUTLIER_LABEL_KEEP, at most OUTLIER_MAX_SHARE)
    apply to both."""
    masks, medians = [], []
    also = also if also is not None else [None] * len(terms)
    for term, size, keep, extra in zip(terms, sizes, kept_masks, also, strict=True):
        weighted = np.asarray(term.weight) > 0
        counted = keep & weighted
        median = float(np.median(size[counted])) if counted.any() else 0.0
        out = weighted & (size > max(ratio * median, OUTLIER_FLOOR))
        if extra is not None:
            out |= weighted & extra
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


def outliers_among_all(terms, sizes, also=None):
    """`gross_outliers` with every configuration counted in the median."""
    kept = [np.ones(t.n_configs, dtype=bool) for t in terms]
    return gross_outliers(terms, sizes, kept, also=also)


def far_from_own_point(own: np.ndarray) -> np.ndarray:
    """The wrong-id screen's size condition: configurations whose distance ``own`` from their
    own point's median is beyond WRONG_ID_RATIO x the median distance (what
    `filed_under_another_point` tests first; callers use it to skip the terminal points on
    clean data)."""
    return own > WRONG_ID_RATIO * np.median(own)


def filed_under_another_point(term, points: np.ndarray) -> np.ndarray:
    """Point data: a mask of the configurations recorded under another point's id, at
    terminal points ``points`` (n_configs, 3): beyond WRONG_ID_RATIO x the median from their
    own point's coordinate-wise median and WRONG_ID_FACTOR x nearer another point's (see
    WRONG_ID_FACTOR). None of them when the term has a single point."""
    labels = np.asarray(term.labels)
    if term.n_labels < 2:
        return np.zeros(len(labels), dtype=bool)
    medians = np.stack([np.median(points[labels == k], axis=0) for k in range(term.n_labels)])
    distance = np.linalg.norm(points[:, None, :] - medians[None, :, :], axis=2)
    rows = np.arange(len(labels))
    own = distance[rows, labels].copy()
    distance[rows, labels] = np.inf
    nearest_other = distance.min(axis=1)
    return far_from_own_point(own) & (WRONG_ID_FACTOR * nearest_other < own)


def sizes_about_medians(term, points: np.ndarray) -> np.ndarray:
    """Point data: each configuration's distance from its group's coordinate-wise median of
    ``points`` ((n_configs, 3): terminal points, or the same less any per-group constant)."""
    labels = np.asarray(term.labels)
    centred = np.empty_like(points)
    for label in np.unique(labels):
        own = labels == label
        centred[own] = points[own] - np.median(points[own], axis=0)
    return np.linalg.norm(centred, axis=1)
