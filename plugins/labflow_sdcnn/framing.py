"""The canonical frame: each film is cut out and scaled to a small square the network sees.

A film mask arrives at any size and scale (200 x 200 px at 0.117 mm/px by default). Rather than
feed the whole crop, the largest blob is framed in a ``GRID`` x ``GRID`` square with a small
border, so a 4 mm film and an 18 mm one both fill the network's view: small films, where a
contact has least room, get the finest sampling, and the input stays tiny. The probe length in
canonical pixels tells the network (and the loss) the scale.

Everything the loss needs that does not depend on the network is computed here once per film:
the signed distance field, the measurable area and its Gaussian-smoothed prior.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from labflow.geometry import ContactRules, MaskRegion, PixelFrame, Pose

GRID = 64  # canonical square side, px
LOSS_GRID = 32  # the loss renders at half the canonical resolution: as accurate, 4x cheaper
BORDER = 0.08  # share of the film's extent left free on each side
MARGIN_PX = 1.0  # extra erosion of the measurable area, canonical px: soaks up resampling
PRIOR_SIGMA_PX = 1.0  # the Gaussian filter that makes the measurable area differentiable


@dataclass(frozen=True)
class Framed:
    """One film in the canonical frame, plus the map back to its mask's pixels.

    A canonical pixel centre ``(i, j)`` sits at input pixel ``origin + (i + 0.5, j + 0.5) / scale
    - 0.5``; see :meth:`to_input`.
    """

    image: np.ndarray  # (2, G, G) float32: film occupancy and normalised signed distance
    prior: np.ndarray  # (L, L) float32: smoothed measurable area at LOSS_GRID, in [0, 1]
    scale: float  # canonical px per input px
    origin: tuple[float, float]  # input-pixel position of the canonical square's corner
    probe_px: float  # probe length, canonical px
    clear_px: float  # edge clearance, canonical px
    sep_px: float  # contact separation, canonical px
    area_px: float  # film area, input px^2
    components: int  # separate blobs in the mask (the largest is framed)
    bbox: tuple[int, int, int, int]  # the framed blob's x0, y0, w, h in input px

    @property
    def scalars(self) -> np.ndarray:
        """Scale hints for the network: probe length and clearance over the grid side."""
        return np.array([self.probe_px / GRID, self.clear_px / GRID], np.float32)

    def to_input(self, xy: np.ndarray) -> np.ndarray:
        """Canonical pixel coordinates (..., 2) to input-mask pixel coordinates."""
        return (np.asarray(xy, float) + 0.5) / self.scale - 0.5 + np.asarray(self.origin)

    def to_canonical(self, xy: np.ndarray) -> np.ndarray:
        """Input-mask pixel coordinates (..., 2) to canonical pixel coordinates."""
        return (np.asarray(xy, float) - np.asarray(self.origin) + 0.5) * self.scale - 0.5

    def to_canonical_poses(self, poses: Sequence[Pose]) -> np.ndarray:
        """Poses in input-mask pixels as (n, 3) canonical x, y and degrees (angles keep)."""
        out = np.zeros((len(poses), 3))
        if len(poses):
            out[:, :2] = self.to_canonical(np.array([[p.x, p.y] for p in poses]))
            out[:, 2] = [p.theta_deg for p in poses]
        return out


def largest_component(mask: np.ndarray) -> tuple[np.ndarray, int, tuple[int, int, int, int]]:
    """The biggest 8-connected blob of a binary mask, the number of blobs and its bbox."""
    m = (np.asarray(mask) != 0).astype(np.uint8)
    # Most films are one blob: counting components by their outer contours (8-connected, as
    # below; an island inside a hole still counts) settles that several times faster than
    # labelling every pixel.
    contours, tree = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    outer = [c for c, node in zip(contours, tree[0], strict=True) if node[3] < 0] if contours \
        else []
    if len(outer) == 1:
        return m.astype(bool), 1, tuple(int(v) for v in cv2.boundingRect(outer[0]))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return m.astype(bool), 0, (0, 0, 0, 0)
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x0, y0, w, h = (int(v) for v in stats[best, :4])
    return labels == best, n - 1, (x0, y0, w, h)


def film_region(mask: np.ndarray) -> MaskRegion:
    """The mask as a core :class:`MaskRegion` in its own pixel frame, cut to the film.

    The cut keeps every film pixel plus a border of background at least as wide as the
    canonical square's (or up to the image edge, which the region treats as outside either
    way), so the signed distance inside the film, and with it every verdict of the core check,
    is that of the whole mask; and the canonical square never reaches past the cut.
    """
    m = np.asarray(mask) != 0
    bx, by, w, h = cv2.boundingRect(m.view(np.uint8))  # the film pixels' box
    if w == 0:
        return MaskRegion(m)
    pad = int(np.ceil(BORDER * (max(w, h) - 1))) + 4
    x0, y0 = max(bx - pad, 0), max(by - pad, 0)
    x1, y1 = min(bx + w + pad, m.shape[1]), min(by + h + pad, m.shape[0])
    return MaskRegion(m[y0:y1, x0:x1], PixelFrame(origin=(float(x0), float(y0)), mm_per_px=1.0))


def frame_mask(
    mask: np.ndarray, mm_per_px: float, rules: ContactRules, region: MaskRegion | None = None
) -> Framed | None:
    """Frame a film mask canonically; None when the mask holds no film.

    ``rules`` are in mm; ``region`` is :func:`film_region` of the mask, if already built. The
    framing is a pure scale and shift, so angles are unchanged.
    """
    # Everything is read off the region's cut, which holds every film pixel: cheaper than the
    # whole mask, and the same.
    region = region if region is not None else film_region(mask)
    cut = region.mask
    ox, oy = (int(round(v)) for v in region.frame.origin)
    blob, count, (bx, by, w, h) = largest_component(cut)
    if count == 0:
        return None
    x0, y0 = bx + ox, by + oy
    side = int(np.ceil(max(w, h) * (1 + 2 * BORDER))) + 2
    # An integer-aligned square around the largest blob's box, from a zero-padded cut.
    sx = x0 + (w - side) // 2
    sy = y0 + (h - side) // 2
    square = np.zeros((side, side), cut.dtype)  # the cut's pixels inside it, zeros beyond
    r0, c0 = sy - oy, sx - ox
    rs, cs = slice(max(r0, 0), min(r0 + side, cut.shape[0])), slice(max(c0, 0),
                                                                   min(c0 + side, cut.shape[1]))
    square[rs.start - r0 : rs.stop - r0, cs.start - c0 : cs.stop - c0] = cut[rs, cs]
    scale = GRID / side
    interp = cv2.INTER_AREA if side > GRID else cv2.INTER_LINEAR
    occupancy = cv2.resize(square.astype(np.float32), (GRID, GRID), interpolation=interp)
    # The signed distance is the core region's own field, read at the canonical pixel centres
    # (its exact transform is reproducible; OpenCV's differs by ~1e-6 px from run to run).
    centres = (np.arange(GRID) + 0.5) / scale - 0.5
    reach = 0.5 * rules.contact_length + rules.edge_clearance
    sdf_mm = np.maximum(region.signed_distance_grid(sx + centres, sy + centres),
                        -reach / mm_per_px) * mm_per_px

    probe_px = rules.contact_length / mm_per_px * scale
    clear_px = rules.edge_clearance / mm_per_px * scale
    sep_px = rules.min_separation / mm_per_px * scale
    # Where a contact may lie: at least the clearance (plus a resampling margin) inside.
    need_mm = rules.edge_clearance + MARGIN_PX / scale * mm_per_px
    measurable = (sdf_mm >= need_mm).astype(np.float32)
    prior = cv2.GaussianBlur(measurable, (0, 0), PRIOR_SIGMA_PX, borderType=cv2.BORDER_CONSTANT)
    prior = cv2.resize(prior, (LOSS_GRID, LOSS_GRID), interpolation=cv2.INTER_AREA)
    sdf_norm = np.clip(sdf_mm / reach, -1.0, 3.0)
    return Framed(
        image=np.stack([occupancy, sdf_norm]).astype(np.float32),
        prior=prior.astype(np.float32),
        scale=scale,
        origin=(float(sx), float(sy)),
        probe_px=float(probe_px),
        clear_px=float(clear_px),
        sep_px=float(sep_px),
        area_px=float(blob.sum()),
        components=count,
        bbox=(x0, y0, w, h),
    )

