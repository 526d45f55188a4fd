"""What a segmenter returns: the one segmenter contract's data types.

A segmenter (``labflow.protocols.Segmenter``) gets a BGR uint8 frame and its scale in px/mm and
returns a :class:`Segmentation`: labels in the frame's own pixels and, per film, a soft edge
score on a window of the frame. Everything after that (films in mm, their regions and crops,
names from the recipe's layout) is the same for every segmenter, so a new one only has to find
masks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

EDGE_LEVEL = 0.5  # a film's edge is where its score crosses this


@dataclass
class SoftMask:
    """One film's edge score on a window of the image; the film is where ``score > 0.5``.

    ``score`` is 1 inside, 0 outside and linear across the edge, so it can be resampled
    (rectified, cropped) and thresholded again without moving the edge. A hard mask is a
    score of 0 or 1.
    """

    y0: int
    x0: int
    score: np.ndarray  # float32 (h, w)

    @property
    def mask(self) -> np.ndarray:
        return self.score > EDGE_LEVEL

    @property
    def window(self) -> tuple[slice, slice]:
        h, w = self.score.shape
        return slice(self.y0, self.y0 + h), slice(self.x0, self.x0 + w)


@dataclass
class Segmentation:
    """What a segmenter found: labels in the image's pixel frame and a soft mask per film."""

    labels: np.ndarray  # uint16 (H, W): 0 background, i + 1 = films[i]
    films: list[SoftMask]
    warnings: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.films)
