"""Scoring a segmentation against truth labels: per-film IoU, films found, spurious segments."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MATCH_IOU = 0.5  # a segment and a true film with IoU above this are the same film


@dataclass
class Score:
    iou: np.ndarray  # (n_true,) best IoU of each true film with any segment
    match: np.ndarray  # (n_true,) the matched segment label, 0 when not found
    spurious: int  # segments that match no true film

    @property
    def found(self) -> int:
        return int((self.match > 0).sum())


def iou_matrix(truth: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(n_true + 1, n_pred + 1) IoU of every pair of labels (row/column 0: background)."""
    nt, npred = int(truth.max()), int(pred.max())
    joint = np.bincount(truth.astype(np.int64).ravel() * (npred + 1) + pred.ravel(),
                        minlength=(nt + 1) * (npred + 1)).reshape(nt + 1, npred + 1)
    area_t, area_p = joint.sum(1), joint.sum(0)
    union = area_t[:, None] + area_p[None, :] - joint
    return joint / np.maximum(union, 1)


def score(truth: np.ndarray, pred: np.ndarray) -> Score:
    m = iou_matrix(truth, pred)[1:, 1:]
    if m.size == 0:
        n = int(truth.max())
        return Score(np.zeros(n), np.zeros(n, int), int(pred.max()))
    best = m.argmax(axis=1)
    iou = m[np.arange(len(m)), best]
    match = np.where(iou > MATCH_IOU, best + 1, 0)
    matched = set(match[match > 0].tolist())
    spurious = sum(1 for k in range(1, m.shape[1] + 1) if k not in matched)
    return Score(iou, match, spurious)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
