"""From a segmentation in image pixels to :class:`~labflow.protocols.Film` objects in mm.

Each film's soft edge score is resampled onto two grids in the robot frame:

* its **crop** for the pose predictors, ``crop_px`` square at ``crop_mm_per_px`` (200 px at
  0.117 mm/px by default, DESIGN.md section 5), centred on the film's centroid, with
  ``crop_frame`` the :class:`~labflow.geometry.PixelFrame` that maps crop pixels to mm;
* its **region**, a :class:`~labflow.geometry.MaskRegion` for the contact check before
  touchdown. By default it is the crop itself, so the end effector checks a pose against the
  very mask the predictor saw (a pixel is 0.117 mm, a quarter of the 0.5 mm edge clearance);
  ``region_mm_per_px`` asks for a finer grid.

Resampling the linear edge score and thresholding it again at one half keeps the edge where
the segmenter put it, at any scale. A pixel map is anything with ``to_mm(px)`` and
``to_px(mm)`` for (..., 2) arrays: a ``PixelFrame`` (a rectified image) or a
``Calibration`` (a raw camera frame).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from labflow.geometry import MaskRegion, PixelFrame
from labflow.protocols import Film
from labflow.segmentation import EDGE_LEVEL, Segmentation, SoftMask
from labflow_vision.rectify import PixelMap, grid_to_px

CROP_PX = 200
CROP_MM_PER_PX = 0.117


def resample(soft: SoftMask, pixel_map: PixelMap, frame: PixelFrame, shape: tuple[int, int]
             ) -> np.ndarray:
    """The film's mask on a grid in mm (bool), from its linear edge score."""
    import cv2

    mx, my = grid_to_px(pixel_map, frame, shape)
    mx = mx - soft.x0
    my = my - soft.y0
    out = cv2.remap(soft.score, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0.0)
    return out > EDGE_LEVEL


def _outline_mm(soft: SoftMask, pixel_map: PixelMap) -> np.ndarray:
    """The film's boundary pixels, in mm."""
    import cv2

    contours, _ = cv2.findContours(soft.mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    pts = np.vstack([c.reshape(-1, 2) for c in contours]).astype(float)
    return pixel_map.to_mm(pts + [soft.x0, soft.y0])


def mask_centroid(soft: SoftMask, pixel_map: PixelMap) -> np.ndarray:
    """The film's area centroid in mm (x, y)."""
    # The mapping is affine to within microns across one film, so the area centroid maps too.
    rows, cols = np.nonzero(soft.mask)
    return pixel_map.to_mm(np.array([cols.mean() + soft.x0, rows.mean() + soft.y0]))


def film_from(soft: SoftMask, pixel_map: PixelMap, film_id: str, image_shape: tuple[int, ...],
              *, crop_px: int = CROP_PX, crop_mm_per_px: float = CROP_MM_PER_PX,
              region_mm_per_px: float | None = None) -> Film | None:
    """One :class:`Film`: region, centroid, crop and crop frame in mm.

    The region is the crop itself (trimmed to the film) unless ``region_mm_per_px`` asks for
    a finer grid, or the film is too large for the crop: then the film is resampled whole.
    """
    centroid = mask_centroid(soft, pixel_map)
    half = 0.5 * (crop_px - 1) * crop_mm_per_px
    cframe = PixelFrame((float(centroid[0] - half), float(centroid[1] - half)), crop_mm_per_px)
    crop = resample(soft, pixel_map, cframe, (crop_px, crop_px))
    if not crop.any():  # a sliver thinner than the crop's pixels: nothing to touch
        return None
    clipped = bool(crop[0].any() or crop[-1].any() or crop[:, 0].any() or crop[:, -1].any())
    if region_mm_per_px is None and not clipped:
        region = _trimmed_region(crop, cframe)
    else:
        outline = _outline_mm(soft, pixel_map)
        res = region_mm_per_px or crop_mm_per_px
        lo = outline.min(0) - 4 * res
        hi = outline.max(0) + 4 * res
        rshape = (int(math.ceil((hi[1] - lo[1]) / res)) + 1,
                  int(math.ceil((hi[0] - lo[0]) / res)) + 1)
        rframe = PixelFrame((float(lo[0]), float(lo[1])), res)
        region = _trimmed_region(resample(soft, pixel_map, rframe, rshape), rframe)
    area = region.area()
    h, w = image_shape[:2]
    sh, sw = soft.score.shape
    m = soft.mask
    cut = bool((soft.y0 == 0 and m[0].any()) or (soft.x0 == 0 and m[:, 0].any())
               or (soft.y0 + sh == h and m[-1].any()) or (soft.x0 + sw == w and m[:, -1].any()))
    metadata: dict[str, Any] = {
        "area_mm2": round(area, 4),
        "equivalent_diameter_mm": round(math.sqrt(4 * area / math.pi), 4),
    }
    if cut:
        metadata["cut_by_frame"] = True  # part of the film lies outside the image
    if clipped:
        metadata["crop_clipped"] = True  # larger than the predictors' crop
    return Film(film_id, region, (float(centroid[0]), float(centroid[1])), metadata,
                crop.astype(np.uint8), cframe)


def _trimmed_region(mask: np.ndarray, frame: PixelFrame, margin: int = 3) -> MaskRegion:
    """A MaskRegion on the mask's bounding box plus a margin (a small distance field)."""
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    r0, c0 = max(rows[0] - margin, 0), max(cols[0] - margin, 0)
    r1, c1 = rows[-1] + margin + 1, cols[-1] + margin + 1
    origin = frame.to_mm(np.array([c0, r0], float))
    return MaskRegion(mask[r0:r1, c0:c1], PixelFrame((float(origin[0]), float(origin[1])),
                                                    frame.mm_per_px))


def make_films(seg: Segmentation, pixel_map: PixelMap, *, prefix: str = "seg",
               image_shape: tuple[int, ...] | None = None, **scales: Any) -> list[Film]:
    """Films ``seg1``..``segN`` (label i + 1 is ``seg{i+1}``, metadata ``label``) in mm.

    The prefix keeps these ids apart from layout ids such as ``F1``.
    """
    shape = image_shape or seg.labels.shape
    films = []
    for i, soft in enumerate(seg.films):
        film = film_from(soft, pixel_map, f"{prefix}{i + 1}", shape, **scales)
        if film is not None:
            film.metadata = {"label": i + 1, **film.metadata}
            films.append(film)
    return films
