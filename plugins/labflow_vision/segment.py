"""The classical film segmenter: contrast to a background model, thresholds, morphology,
distance-transform watershed, size and shape filters, and a sub-pixel edge per film.

1. **Background.** A film-free estimate of what bare glass looks like at every pixel: the
   most common colour around each point of a coarse grid first (glass is one tight colour,
   films are many), then masked (normalised) Gaussian averages that leave out the films
   found so far, reweighted so that films not yet found do not pull them along either.
   Uneven light, vignetting, glare and tinted light are all smooth, so they end up in the
   background and cancel in the next step.
2. **Contrast.** Each pixel's colour difference to the background, relative to the
   background (so a shadowed corner counts like a bright one). Pale, bromide-rich films differ
   in hue; dark, iodide-rich ones in brightness; both give contrast.
3. **Detection** at a coarse scale (about 7 px/mm): a threshold relative to the frame's own
   contrast noise (adaptive: no fixed grey level), an opening that removes dust and the glass
   edge, and holes filled (pinholes, coffee rings, degraded patches). A blob whose size or
   shape is no drop is looked at again at higher levels, where films joined by a glare or
   shading residue come apart, and split by a distance-transform watershed when that fails
   (films that nearly touch). The background is then re-estimated without the drops found,
   three times in all.
4. **Edges** at full resolution, per film: each pixel's colour difference is projected on the
   film's own contrast direction (film rim minus background), giving a score that runs
   linearly from 0 on glass to 1 on film across the blurred edge. The edge is where the score
   crosses one half: unbiased, so small films keep their area.
5. **Filters.** Size (equivalent diameter) and shape (solidity, elongation) in mm reject
   specks, fibres, reflections and what is left of the slide's edges.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.segmentation import EDGE_LEVEL, Segmentation, SoftMask

WORK_PX_PER_MM = 7.0  # the detection scale: 3.5 px across the narrowest gap between films
MODE_TILE_MM = 6.0  # first background: the glass colour's mode on this grid (2x windows)
BACKGROUND_SIGMA_MM = 2.5  # masked background passes: follow glare and vignetting
RIM_BAND_PX = (1.5, 3.5)  # where, inside the edge, a film's own colour is read (full res)
LEVEL_STEPS = (1.0, 1.6, 2.6, 4.2)  # detection levels tried inside blobs that are no drop


class ClassicalParams(BaseModel):
    """Tuning of :class:`ClassicalSegmenter`; lengths in mm."""

    model_config = ConfigDict(extra="forbid")
    min_diameter_mm: float = Field(2.5, gt=0, description="smaller blobs are specks")
    max_diameter_mm: float = Field(16.0, gt=0, description="larger blobs are not one drop")
    min_solidity: float = Field(0.9, gt=0, le=1, description="area over convex-hull area")
    max_elongation: float = Field(1.8, ge=1, description="long over short axis (moments)")
    threshold: float = Field(3.5, gt=0, description="detection level, x the contrast noise")
    min_contrast: float = Field(
        0.12, ge=0, description="detection floor: above smooth background residue (glare)")


def _ellipse(radius: int) -> np.ndarray:
    import cv2

    d = 2 * max(radius, 1) + 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))


def fill_holes(mask: np.ndarray, closed: tuple[bool, bool, bool, bool] = (False,) * 4
               ) -> np.ndarray:
    """A binary mask with every hole (background not connected to an open side) filled.

    ``closed`` = (top, bottom, left, right) marks sides that are the image's own border: a
    film cut by the frame encloses its holes against it.
    """
    import cv2

    m = np.pad(mask.astype(np.uint8), 1)
    top, bottom, left, right = closed
    for side, shut in ((np.s_[0, :], top), (np.s_[-1, :], bottom), (np.s_[:, 0], left),
                       (np.s_[:, -1], right)):
        if shut:
            m[side] = 1
    for (y, x), shut in (((0, 0), top and left), ((0, -1), top and right),
                         ((-1, 0), bottom and left), ((-1, -1), bottom and right)):
        m[y, x] = 1 if shut else 0
    flood = m.copy()
    h, w = m.shape
    for (x, y), shut in (((w // 2, 0), top), ((w // 2, h - 1), bottom), ((0, h // 2), left),
                         ((w - 1, h // 2), right)):
        if not shut and flood[y, x] == 0:  # each open side's padding is one clear line
            cv2.floodFill(flood, None, (x, y), 2)
    return (flood != 2)[1:-1, 1:-1] | mask.astype(bool)


def shape_of(mask: np.ndarray) -> tuple[float, float, float]:
    """(area px, solidity, elongation) of a binary blob."""
    import cv2

    m = mask.astype(np.uint8)
    area = float(m.sum())
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours or area < 3:
        return area, 0.0, math.inf
    hull = cv2.convexHull(max(contours, key=cv2.contourArea))
    # The hull runs through pixel centres: half a pixel all round makes it a pixel count.
    solidity = area / max(cv2.contourArea(hull) + 0.5 * cv2.arcLength(hull, True), 1.0)
    mom = cv2.moments(m, binaryImage=True)
    mu20, mu02, mu11 = mom["mu20"], mom["mu02"], mom["mu11"]
    root = math.hypot(mu20 - mu02, 2 * mu11)
    lo, hi = (mu20 + mu02 - root) / 2, (mu20 + mu02 + root) / 2
    return area, min(solidity, 1.0), math.sqrt(hi / lo) if lo > 0 else math.inf


class ClassicalSegmenter:
    """Finds drop-cast films with OpenCV: no training, no weights (see the module doc)."""

    Params = ClassicalParams

    def __init__(self, **params: object) -> None:
        self.params = ClassicalParams.model_validate(params)

    # --- the segmenter contract (labflow.protocols.Segmenter) ------------------------------

    def find(self, image: np.ndarray, px_per_mm: float) -> Segmentation:
        """Segment a BGR uint8 frame whose scale is about ``px_per_mm``."""
        import cv2

        from labflow_vision.imageio import as_bgr8

        if not (math.isfinite(px_per_mm) and px_per_mm > 0):
            raise ValueError(f"the image scale must be a positive px/mm, not {px_per_mm}")
        img = as_bgr8(image)
        h, w = img.shape[:2]
        warnings = _exposure_warnings(img)
        scale = min(1.0, WORK_PX_PER_MM / px_per_mm)
        work = cv2.resize(img, (max(round(w * scale), 1), max(round(h * scale), 1)),
                          interpolation=cv2.INTER_AREA).astype(np.float32)
        work_px_mm = px_per_mm * scale
        # Each pass masks the drops it found out of the next background, so the background
        # converges on bare glass; what is no drop (a glare residue of the first, coarse
        # estimate) is left in, for the next background to absorb.
        bg = self._background(work, None, work_px_mm)
        films_mask = None
        for _ in range(3):
            coarse = self._detect(work, bg, films_mask, work_px_mm)
            films_mask = coarse > 0
            bg = self._background(work, films_mask, work_px_mm)
        bg_full = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
        films = self._refine(img, bg_full, coarse, px_per_mm)
        labels = np.zeros((h, w), np.uint16)
        for i, soft in enumerate(films):
            labels[soft.window][soft.mask] = i + 1
        if not films:
            warnings.append("no films found")
        return Segmentation(labels, films, warnings)

    # --- steps ----------------------------------------------------------------------------

    def _background(self, work: np.ndarray, films: np.ndarray | None, px_mm: float
                    ) -> np.ndarray:
        """Bare glass at every working pixel.

        The masked averages start from half the working scale, which still resolves the
        narrowest glass between films (0.5 mm, ~2 px): dense layouts need it to see glass
        between the films. Without a mask (the first pass) it is the colour mode.
        """
        import cv2

        h, w = work.shape[:2]
        if films is None:
            return _mode_background(work, px_mm)
        q = 2
        small = cv2.resize(work, (max(w // q, 1), max(h // q, 1)), interpolation=cv2.INTER_AREA)
        grown = cv2.dilate(films.astype(np.uint8), _ellipse(round(0.3 * px_mm)))
        share = cv2.resize(grown.astype(np.float32), small.shape[1::-1],
                           interpolation=cv2.INTER_AREA)
        glass = share < 0.25
        weight = glass
        for _ in range(3):
            # Reweighted: what still differs from the smooth estimate is left out of the
            # next one, so films not found yet (under glare, say) cannot pull it along.
            est = _masked_mean(small, weight.astype(np.float32), px_mm / q)
            rel = (small - est) / (est + 8.0)
            rel = np.sqrt((rel * rel).sum(axis=2))
            tol = max(4 * 1.27 * float(np.percentile(rel[glass], 25)) if glass.any() else 0.0,
                      0.5 * self.params.min_contrast)
            weight = glass & (rel < tol)
        return cv2.resize(est, (w, h), interpolation=cv2.INTER_LINEAR)

    def _detect(self, work: np.ndarray, bg: np.ndarray, films: np.ndarray | None,
                px_mm: float) -> np.ndarray:
        """Coarse film labels (int32) on the working image: drop-like blobs only."""
        import cv2

        p = self.params
        # Relative to the background (a dark bed counts like a bright one); +8 DN keeps a
        # black bed's noise from exploding.
        diff = cv2.GaussianBlur((work - bg) / (bg + 8.0), (0, 0), 0.8)
        ones = np.ones((1, 3), np.float32)
        contrast = cv2.sqrt(cv2.transform(diff * diff, ones).reshape(diff.shape[:2]))
        sample = contrast[::3, ::3] if films is None else contrast[::2, ::2][~films[::2, ::2]]
        # Noise as the median of glass alone would give it, read off the lower quartile:
        # films (up to half the frame, and any not yet found) lie above it. For noise alone
        # (chi, 3 channels) the median is 1.27 times the lower quartile.
        noise = 1.27 * float(np.percentile(sample, 25)) if sample.size else 0.0
        level = max(p.threshold * noise, p.min_contrast)
        h, w = contrast.shape
        drops: list[tuple[tuple[int, int, int, int], np.ndarray]] = []
        self._collect(contrast, (0, h, 0, w), None, level, 0, drops, px_mm)
        out = np.zeros(contrast.shape, np.int32)
        for k, ((y0, y1, x0, x1), part) in enumerate(drops, start=1):
            out[y0:y1, x0:x1][part] = k
        return out

    def _collect(self, contrast: np.ndarray, win: tuple[int, int, int, int],
                 allowed: np.ndarray | None, level: float, depth: int,
                 drops: list[tuple[tuple[int, int, int, int], np.ndarray]], px_mm: float
                 ) -> int:
        """Add the drop-like blobs above ``level`` in a window to ``drops``; how many.

        A blob that is no drop is looked at again at a higher level first (films joined by a
        glare or shading residue come apart there), and split by a distance-transform
        watershed only when that finds nothing (films that really touch).
        """
        import cv2

        y0, y1, x0, x1 = win
        raw = contrast[y0:y1, x0:x1] > level
        if allowed is not None:
            raw &= allowed
        raw = cv2.morphologyEx(raw.astype(np.uint8), cv2.MORPH_OPEN,
                               _ellipse(round(0.3 * px_mm)))
        raw = fill_holes(raw).astype(np.uint8)  # rings, pinholes, specks on a film
        n, lab, stats, _ = cv2.connectedComponentsWithStats(raw, connectivity=8)
        min_area = 0.5 * math.pi * (0.5 * self.params.min_diameter_mm * px_mm) ** 2
        found = 0
        for i in range(1, n):
            x, y, bw, bh, area = stats[i]
            if area < min_area:
                continue
            sub = (y0 + y, y0 + y + bh, x0 + x, x0 + x + bw)
            blob = lab[y:y + bh, x:x + bw] == i
            if self._drop_like(blob, px_mm):
                parts = [blob]
            else:
                if depth + 1 < len(LEVEL_STEPS):
                    step = LEVEL_STEPS[depth + 1] / LEVEL_STEPS[depth]
                    got = self._collect(contrast, sub, blob, level * step, depth + 1, drops,
                                        px_mm)
                    if got:
                        found += got
                        continue
                parts = self._split(blob, px_mm)
                if not all(self._drop_like(part, px_mm) for part in parts):
                    continue
            drops += [(sub, part) for part in parts]
            found += len(parts)
        return found

    def _drop_like(self, blob: np.ndarray, px_mm: float) -> bool:
        p = self.params
        area, solidity, elongation = shape_of(blob)
        lo = math.pi * (0.5 * p.min_diameter_mm * px_mm) ** 2
        hi = math.pi * (0.5 * p.max_diameter_mm * px_mm) ** 2
        return lo <= area <= hi and solidity >= p.min_solidity and elongation <= p.max_elongation

    def _split(self, blob: np.ndarray, px_mm: float) -> list[np.ndarray]:
        """One blob, or its parts when it is too concave to be one drop (watershed)."""
        import cv2

        _, solidity, _ = shape_of(blob)
        if solidity >= self.params.min_solidity:
            return [blob]
        m = np.pad(blob.astype(np.uint8), 2)
        dist = cv2.distanceTransform(m, cv2.DIST_L2, 5)
        peaks = (dist >= 0.5 * dist.max()).astype(np.uint8)
        n, markers = cv2.connectedComponents(peaks)
        if n <= 2:
            return [blob]
        markers = markers.astype(np.int32)
        markers[m == 0] = n  # the outside is one more basin, so films never leak into it
        relief = cv2.cvtColor((255 * (1 - dist / dist.max())).astype(np.uint8),
                              cv2.COLOR_GRAY2BGR)
        cv2.watershed(relief, markers)
        return [(markers == k)[2:-2, 2:-2] for k in range(1, n)]

    def _refine(self, img: np.ndarray, bg: np.ndarray, coarse: np.ndarray, px_mm: float
                ) -> list[SoftMask]:
        """A sub-pixel edge score per coarse film, at full resolution; filtered by shape.

        ``coarse`` holds the working-scale labels; each film's window is brought to full
        resolution on its own (nearest neighbour), never the whole frame.
        """
        import cv2
        from scipy.ndimage import find_objects

        p = self.params
        h, w = img.shape[:2]
        sy, sx = coarse.shape[0] / h, coarse.shape[1] / w  # working px per full px
        pad = max(4, round(0.7 * px_mm))
        kept: list[SoftMask] = []
        lo_area = math.pi * (0.5 * p.min_diameter_mm * px_mm) ** 2
        hi_area = math.pi * (0.5 * p.max_diameter_mm * px_mm) ** 2
        for k, box in enumerate(find_objects(coarse), start=1):
            if box is None:
                continue
            y0 = max(int(box[0].start / sy) - pad, 0)
            y1 = min(int(math.ceil(box[0].stop / sy)) + pad, h)
            x0 = max(int(box[1].start / sx) - pad, 0)
            x1 = min(int(math.ceil(box[1].stop / sx)) + pad, w)
            rows = np.minimum(((np.arange(y0, y1) + 0.5) * sy).astype(int), coarse.shape[0] - 1)
            cols = np.minimum(((np.arange(x0, x1) + 0.5) * sx).astype(int), coarse.shape[1] - 1)
            lab = coarse[np.ix_(rows, cols)]
            mask = lab == k
            core = cv2.erode(mask.astype(np.uint8), _ellipse(3)) > 0
            others = cv2.dilate(((lab > 0) & ~mask).astype(np.uint8), _ellipse(2)) > 0
            reach = (cv2.dilate(mask.astype(np.uint8), _ellipse(4)) > 0) & ~others
            closed = (y0 == 0, y1 == h, x0 == 0, x1 == w)
            d = img[y0:y1, x0:x1].astype(np.float32) - bg[y0:y1, x0:x1]
            d = cv2.GaussianBlur(d, (0, 0), 0.7)
            score = None
            for _ in range(2):  # the second pass reads the rim from the refined edge
                result = _edge_score(d, mask, core, reach, closed)
                if result is None:
                    break
                score, mask = result
            if score is None or not mask.any():
                continue
            # The same filters as detection, with a little slack on solidity: the finer
            # edge shows the rim's wobble that the coarse scale smoothed away.
            area, solidity, elongation = shape_of(mask)
            if not (lo_area <= area <= hi_area) or solidity < p.min_solidity * 0.95 \
                    or elongation > p.max_elongation:
                continue
            kept.append(SoftMask(y0, x0, score))
        return kept


def _masked_mean(img: np.ndarray, weight: np.ndarray, px_mm: float) -> np.ndarray:
    """A Gaussian average of ``img`` over the weighted pixels (normalised convolution).

    Where the weights are scarce (films on every side) a wider average takes over. Each
    average runs on an image shrunk to about three pixels per sigma: it is smooth anyway.
    """
    import cv2

    h, w = img.shape[:2]
    est = img
    sparse = np.ones((h, w, 1), bool)
    for sigma_mm in (BACKGROUND_SIGMA_MM, 3 * BACKGROUND_SIGMA_MM, 9 * BACKGROUND_SIGMA_MM):
        sigma = sigma_mm * px_mm
        f = max(1, int(sigma // 3))
        size = (max(w // f, 1), max(h // f, 1))
        num = cv2.resize(img * weight[..., None], size, interpolation=cv2.INTER_AREA)
        den = cv2.resize(weight, size, interpolation=cv2.INTER_AREA)
        num = cv2.GaussianBlur(num, (0, 0), sigma / f)
        den = cv2.GaussianBlur(den, (0, 0), sigma / f)
        num = cv2.resize(num, (w, h), interpolation=cv2.INTER_LINEAR)
        den = cv2.resize(den, (w, h), interpolation=cv2.INTER_LINEAR)[..., None]
        est = np.where(sparse, num / np.maximum(den, 1e-6), est)
        sparse = sparse & (den < 0.05)
        if not sparse.any():
            break
    return est


def _mode_background(work: np.ndarray, px_mm: float, tile_mm: float = MODE_TILE_MM,
                     bin_dn: float = 8.0) -> np.ndarray:
    """A first background: the most common colour around each point of a coarse grid.

    Glass is one tight colour cluster (noise only), while films are many clusters, each
    textured and ringed; so the mode is glass even where films cover most of the window,
    which defeats a median in dense layouts.
    """
    import cv2

    h, w = work.shape[:2]
    t = max(8, round(tile_mm * px_mm))
    ys = np.arange(0, h + t - 1, t)
    xs = np.arange(0, w + t - 1, t)
    grid = np.empty((len(ys), len(xs), 3), np.float32)
    q = np.clip(work[::2, ::2] / bin_dn, 0, 255 / bin_dn).astype(np.int32)
    levels = int(255 / bin_dn) + 1
    keys = (q[..., 0] * levels + q[..., 1]) * levels + q[..., 2]
    half = t // 2  # in the subsampled image, a window twice the tile
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            sl = np.s_[max(y // 2 - half, 0):y // 2 + half, max(x // 2 - half, 0):x // 2 + half]
            k = keys[sl].ravel()
            peak = int(np.bincount(k).argmax())
            pix = work[::2, ::2][sl].reshape(-1, 3)
            grid[i, j] = pix[k == peak].mean(axis=0)
    # Interpolate the grid (nodes every tile, first at pixel 0) over the image.
    qx = np.broadcast_to(np.arange(w, dtype=np.float32) / t, (h, w))
    qy = np.broadcast_to((np.arange(h, dtype=np.float32) / t)[:, None], (h, w))
    smooth = cv2.GaussianBlur(grid, (3, 3), 0.8)
    return cv2.remap(smooth, np.ascontiguousarray(qx), np.ascontiguousarray(qy),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _edge_score(d: np.ndarray, mask: np.ndarray, core: np.ndarray, reach: np.ndarray,
                closed: tuple[bool, bool, bool, bool]) -> tuple[np.ndarray, np.ndarray] | None:
    """Project colour differences on the film's rim colour; the blob where score > 0.5.

    ``core`` (deep inside the coarse blob) counts as film wherever it clearly differs from
    glass, so a coffee ring of another hue than the rim cannot cut the film in two. Nothing
    outside ``reach`` (the coarse blob, a little grown, less other films) can be film: noise
    on glass that happens to resemble the rim must not grow out of the edge.
    """
    import cv2

    inside = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    band = (inside > RIM_BAND_PX[0]) & (inside <= RIM_BAND_PX[1])
    if band.sum() < 8:
        band = inside > 0
    rim = d[band].mean(axis=0)
    norm = float(rim @ rim)
    if norm < 1e-6:
        return None
    score = cv2.transform(d, (rim / norm).reshape(1, 3).astype(np.float32)).reshape(d.shape[:2])
    score[~reach] = 0.0
    power = cv2.transform(d * d, np.ones((1, 3), np.float32)).reshape(d.shape[:2])
    film = (score > EDGE_LEVEL) | (core & (power > 0.09 * norm))
    n, lab = cv2.connectedComponents(film.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    overlap = np.bincount(lab[mask], minlength=n)
    overlap[0] = 0
    if overlap.max() == 0:
        return None
    blob = fill_holes(lab == int(overlap.argmax()), closed)
    # Inside the blob the film is film, whatever its texture; outside it, nothing is.
    # Resampling must not move the edge, so only the edge band keeps its linear score.
    score = np.clip(score, 0.0, 1.0)
    near = cv2.dilate(blob.astype(np.uint8), _ellipse(2)) > 0
    score[~near] = 0.0
    score[near & ~blob] = np.minimum(score[near & ~blob], 0.49)
    score[blob] = np.maximum(score[blob], 0.51)
    score[cv2.erode(blob.astype(np.uint8), _ellipse(2)) > 0] = 1.0
    return score, blob


def _exposure_warnings(img: np.ndarray) -> list[str]:
    import cv2

    grey = cv2.cvtColor(img[::4, ::4], cv2.COLOR_BGR2GRAY)
    dark, bright = float((grey < 8).mean()), float((grey > 247).mean())
    out = []
    if dark > 0.9:
        out.append(f"frame is {dark:.0%} black: check the light and the exposure")
    if bright > 0.9:
        out.append(f"frame is {bright:.0%} white (saturated): lower the exposure")
    if float(grey.std()) < 1.0:
        out.append("frame is uniform: nothing to segment")
    return out
