"""Poses, frames, regions, and the one contact-validity check.

Conventions (DESIGN.md, section 5):

* Image pixels: x right, y down. A pose is ``(x, y, theta_deg)``: the midpoint of the contact
  segment and its angle, measured from +x toward +y.
* Robot frame: X, Y in mm and yaw in degrees; the pose names the contact point, not the pivot.
  In the simulated lab the frames are aligned, so theta in a rectified image equals robot yaw.

The contact check is the single implementation used by the end effectors (before touchdown)
and by the pose predictors (for repair and for metrics). It works in any frame: give the rules
in mm and the region's units per mm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol, runtime_checkable

import numpy as np

_EPS = 1e-9


@dataclass(frozen=True)
class Pose:
    """A contact pose: segment midpoint (x, y) and angle theta in degrees."""

    x: float
    y: float
    theta_deg: float

    def endpoints(self, length: float) -> tuple[np.ndarray, np.ndarray]:
        """The two ends of a contact segment of ``length`` centred on the pose."""
        t = math.radians(self.theta_deg)
        half = 0.5 * length * np.array([math.cos(t), math.sin(t)])
        mid = np.array([self.x, self.y])
        return mid - half, mid + half

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.x, self.y, self.theta_deg))

    def as_list(self) -> list[float]:
        return [self.x, self.y, self.theta_deg]


@dataclass(frozen=True)
class PixelFrame:
    """Maps pixel coordinates (x right, y down, pixel centres at integers) to a plane in mm.

    ``origin`` is where pixel (0, 0)'s centre lies; axes are aligned with the plane's X and Y.
    """

    origin: tuple[float, float] = (0.0, 0.0)
    mm_per_px: float = 1.0

    def to_mm(self, pts: np.ndarray) -> np.ndarray:
        return np.asarray(pts, float) * self.mm_per_px + np.asarray(self.origin)

    def to_px(self, pts: np.ndarray) -> np.ndarray:
        return (np.asarray(pts, float) - np.asarray(self.origin)) / self.mm_per_px

    def pose_to_mm(self, pose: Pose) -> Pose:
        x, y = self.to_mm(np.array([pose.x, pose.y]))
        return Pose(float(x), float(y), pose.theta_deg)

    def pose_to_px(self, pose: Pose) -> Pose:
        x, y = self.to_px(np.array([pose.x, pose.y]))
        return Pose(float(x), float(y), pose.theta_deg)


# --- Regions --------------------------------------------------------------------------------


@runtime_checkable
class Region(Protocol):
    """A closed area in some frame that a contact segment must stay inside."""

    def clearance(self, a: np.ndarray, b: np.ndarray) -> float:
        """Smallest distance from segment ``ab`` to the edge; negative if any part is outside."""
        ...

    def area(self) -> float: ...


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` (..., 2) to segments ``ab`` (broadcasting)."""
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, axis=-1), _EPS)
    t = np.clip(np.sum((p - a) * ab, axis=-1) / denom, 0.0, 1.0)
    nearest = a + t[..., None] * ab
    return np.linalg.norm(p - nearest, axis=-1)


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (
        b[..., 0] - o[..., 0]
    )


def segments_cross(a1: np.ndarray, b1: np.ndarray, a2: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Whether segments ``a1b1`` and ``a2b2`` properly cross (broadcasting)."""
    d1 = _cross(a2, b2, a1)
    d2 = _cross(a2, b2, b1)
    d3 = _cross(a1, b1, a2)
    d4 = _cross(a1, b1, b2)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def segment_distance(a1: np.ndarray, b1: np.ndarray, a2: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """Shortest distance between segments ``a1b1`` and ``a2b2``; zero where they cross."""
    a1, b1, a2, b2 = np.broadcast_arrays(*(np.asarray(v, float) for v in (a1, b1, a2, b2)))
    # Each endpoint against the other segment, in one vectorised call (this runs per contact
    # pair in every check, so its fixed cost matters).
    d = point_segment_distance(
        np.stack([a1, b1, a2, b2]), np.stack([a2, a2, a1, a1]), np.stack([b2, b2, b1, b1])
    ).min(axis=0)
    return np.where(segments_cross(a1, b1, a2, b2), 0.0, d)


@dataclass(frozen=True)
class PolygonRegion:
    """A simple polygon; exact distances, used for hand-made cases and simulator truth."""

    vertices: np.ndarray  # (n, 2)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, float)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
            raise ValueError("a polygon needs at least 3 (x, y) vertices")
        object.__setattr__(self, "vertices", v)

    def _edges(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices, np.roll(self.vertices, -1, axis=0)

    def contains(self, pts: np.ndarray) -> np.ndarray:
        """Even-odd rule point-in-polygon for points (..., 2)."""
        pts = np.asarray(pts, float)
        a, b = self._edges()
        px, py = pts[..., 0, None], pts[..., 1, None]
        straddles = (a[:, 1] > py) != (b[:, 1] > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_at = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
        return (np.sum(straddles & (px < x_at), axis=-1) % 2) == 1

    def clearance(self, a: np.ndarray, b: np.ndarray) -> float:
        ea, eb = self._edges()
        a, b = np.asarray(a, float), np.asarray(b, float)
        dist = float(np.min(segment_distance(a, b, ea, eb)))
        mid_inside = bool(self.contains((a + b) / 2))
        crosses = bool(np.any(segments_cross(a, b, ea, eb)))
        if mid_inside and not crosses:
            return dist
        return -dist if dist > 0 else -_EPS

    def area(self) -> float:
        x, y = self.vertices[:, 0], self.vertices[:, 1]
        return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))

    def centroid(self) -> np.ndarray:
        """The area centroid (x, y), in the polygon's units."""
        x, y = self.vertices[:, 0], self.vertices[:, 1]
        xn, yn = np.roll(x, -1), np.roll(y, -1)
        cross = x * yn - xn * y
        return np.array([np.sum((x + xn) * cross), np.sum((y + yn) * cross)]) / (3.0 * cross.sum())


def _cells(coord: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per axis: the cell a bilinear read starts from, the fraction into it, and whether the
    coordinate lies more than half a pixel beyond the ``n`` pixels."""
    # minimum/maximum rather than np.clip: this runs for every contact check, and np.clip's
    # Python-level overhead was a third of its cost on short segments.
    i0 = np.minimum(np.maximum(np.floor(coord).astype(np.intp), 0), n - 2)
    frac = np.minimum(np.maximum(coord - i0, 0.0), 1.0)
    return i0, frac, (coord < -0.5) | (coord > n - 0.5)


def _mix(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, fx: np.ndarray,
         fy: np.ndarray) -> np.ndarray:
    """Bilinear mix of a cell's corners (top-left, top-right, bottom-left, bottom-right)."""
    top = a + fx * (b - a)
    bottom = lo + fx * (hi - lo)
    return top + fy * (bottom - top)


def sample_bilinear(
    raster: np.ndarray, frame: PixelFrame, pts: np.ndarray, outside: float = 0.0
) -> np.ndarray:
    """Bilinear read of a 2-D raster placed by ``frame`` at points (..., 2) in the frame's units.

    Points more than half a pixel beyond the raster read as ``outside``.
    """
    px = frame.to_px(pts)
    h, w = raster.shape
    x0, fx, off_x = _cells(px[..., 0], w)
    y0, fy, off_y = _cells(px[..., 1], h)
    flat = raster.ravel()  # a view for the contiguous rasters regions keep
    i = y0 * w + x0
    val = _mix(flat[i], flat[i + 1], flat[i + w], flat[i + w + 1], fx, fy)
    return np.where(off_x | off_y, outside, val)


def exact_edt(binary: np.ndarray) -> np.ndarray:
    """Exact Euclidean distance from each nonzero pixel to the nearest zero one (float64).

    OpenCV's exact transform is several times faster than SciPy's but returns float32, whose
    last bit varied between calls here. Distances between pixel centres are square roots of
    integers, so rounding the squared float32 result recovers the integer exactly (its error is
    ~1e-4, far below 0.5) and the float64 root is then bit-for-bit reproducible and equal to
    SciPy's.
    """
    return _exact_root(_transform(np.ascontiguousarray(binary, np.uint8)))


def _transform(binary: np.ndarray) -> np.ndarray:
    """OpenCV's exact transform of a contiguous uint8 image (float32, see :func:`exact_edt`)."""
    import cv2

    return cv2.distanceTransform(binary, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def _exact_root(dist: np.ndarray) -> np.ndarray:
    """float32 pixel distances made exact in float64 (see :func:`exact_edt`), a new array."""
    out = np.square(dist, dtype=np.float64)
    np.rint(out, out=out)
    return np.sqrt(out, out=out)


def sample_bilinear_grid(
    raster: np.ndarray, frame: PixelFrame, xs: np.ndarray, ys: np.ndarray, outside: float = 0.0
) -> np.ndarray:
    """:func:`sample_bilinear` on the grid of points (xs[j], ys[i]), shape (len(ys), len(xs)).

    The same arithmetic, element for element (so the same values), with the per-axis work done
    once per row and column: a 64 x 64 grid costs a third as much.
    """
    h, w = raster.shape
    x0, fx, off_x = _cells((np.asarray(xs, float) - frame.origin[0]) / frame.mm_per_px, w)
    y0, fy, off_y = _cells((np.asarray(ys, float) - frame.origin[1]) / frame.mm_per_px, h)
    # Flat gathers: several times cheaper than indexing the raster by row and column arrays.
    flat = np.ascontiguousarray(raster).ravel()
    i = (y0 * w)[:, None] + x0[None, :]
    val = _mix(flat.take(i), flat.take(i + 1), flat.take(i + w), flat.take(i + w + 1),
               fx[None, :], fy[:, None])
    return np.where(off_x[None, :] | off_y[:, None], outside, val)


class MaskRegion:
    """A binary mask placed in a frame; distances come from a signed distance field.

    The field is built once (Euclidean distance transform) and sampled bilinearly along the
    segment at steps much finer than a pixel, so the check costs microseconds per contact.
    """

    def __init__(self, mask: np.ndarray, frame: PixelFrame | None = None) -> None:
        m = np.asarray(mask) != 0
        if m.ndim != 2:
            raise ValueError("a mask region needs a 2-D mask")
        self.mask = m
        self.frame = frame or PixelFrame()
        # The signed field: the distance to the other side, shifted half a pixel towards the
        # edge, positive inside. An empty mask is far outside everywhere.
        if m.any():
            import cv2

            def ringed(img: np.ndarray, value: int) -> np.ndarray:
                # A one-pixel ring, so pixels on the array border count as next to the outside.
                return cv2.copyMakeBorder(img, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=value)

            pixels = m.view(np.uint8)
            dist = _transform(ringed(1 - pixels, 1))[1:-1, 1:-1].copy()
            # Inside, the nearest outside pixel lies within the mask's box and the ring around
            # it, so the (costly) transform runs on that box alone. Each transform is zero on
            # the other side, so their sum holds both distances.
            x, y, w, h = cv2.boundingRect(pixels)
            dist[y : y + h, x : x + w] += _transform(ringed(pixels[y : y + h, x : x + w],
                                                            0))[1:-1, 1:-1]
            sdf = _exact_root(dist)
            sdf -= 0.5
            np.negative(sdf, out=sdf, where=~m)
        else:
            sdf = np.full(m.shape, 0.5 - 1e9)
        self._sdf = sdf  # contiguous: it is sampled flat

    def signed_distance(self, pts: np.ndarray) -> np.ndarray:
        """Signed distance (frame units, positive inside) at points (..., 2) in the frame."""
        return sample_bilinear(self._sdf, self.frame, pts, outside=-np.inf) * self.frame.mm_per_px

    def signed_distance_grid(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """:meth:`signed_distance` on the grid (xs[j], ys[i]): shape (len(ys), len(xs))."""
        return sample_bilinear_grid(self._sdf, self.frame, xs, ys, outside=-np.inf) * (
            self.frame.mm_per_px
        )

    def clearance(self, a: np.ndarray, b: np.ndarray) -> float:
        a, b = np.asarray(a, float), np.asarray(b, float)
        step = b - a
        t = np.linspace(0.0, 1.0, int(self._reads(step)))[:, None]
        return float(np.min(self.signed_distance(a + t * step)))

    def clearances(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """:meth:`clearance` of each segment ``a[i] b[i]`` (arrays (n, 2)), in one pass."""
        a, b = np.asarray(a, float).reshape(-1, 2), np.asarray(b, float).reshape(-1, 2)
        step = b - a
        counts = self._reads(step).tolist()
        if len(set(counts)) != 1:  # segments of several lengths: one at a time
            return np.array([self.clearance(a[i], b[i]) for i in range(len(a))])
        t = np.linspace(0.0, 1.0, counts[0])[None, :, None]
        return self.signed_distance(a[:, None, :] + t * step[:, None, :]).min(axis=1)

    def _reads(self, step: np.ndarray) -> np.ndarray:
        """Points read along segments ``step`` (..., 2) long: four per pixel, both ends."""
        length_px = np.sqrt(step[..., 0] * step[..., 0] + step[..., 1] * step[..., 1]) / (
            self.frame.mm_per_px)
        return np.maximum(2, np.ceil(length_px * 4).astype(np.intp) + 1)

    def area(self) -> float:
        return float(self.mask.sum()) * self.frame.mm_per_px**2

    def centroid(self) -> np.ndarray:
        """The area centroid (x, y) of the mask's pixels, in the frame's mm."""
        rows, cols = np.nonzero(self.mask)
        if not len(rows):
            raise ValueError("an empty region has no centroid")
        return self.frame.to_mm(np.array([cols.mean(), rows.mean()]))


# --- The contact-validity check -------------------------------------------------------------


@dataclass(frozen=True)
class ContactRules:
    """What makes a contact valid. Lengths in mm; DESIGN.md defaults.

    ``contact_length`` is the contact segment: a probe's outer tip to outer tip, a stylus's
    reported stroke.
    """

    contact_length: float = 4.5
    edge_clearance: float = 0.5
    min_separation: float = 0.5
    yaw_min_deg: float = 0.0
    yaw_max_deg: float = 44.0

    def in_units(self, units_per_mm: float) -> ContactRules:
        """The same rules with lengths expressed in another unit (e.g. pixels)."""
        return replace(
            self,
            contact_length=self.contact_length * units_per_mm,
            edge_clearance=self.edge_clearance * units_per_mm,
            min_separation=self.min_separation * units_per_mm,
        )


DEFAULT_RULES = ContactRules()


@dataclass(frozen=True)
class Verdict:
    """The outcome of a contact check: ``ok``, or the reason it failed."""

    ok: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


def _endpoints(poses: Sequence[Pose], length: float) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`Pose.endpoints` of many poses as two (n, 2) arrays, the same arithmetic element
    for element (so the same values); NaN for a pose that is not finite."""
    mid = np.full((len(poses), 2), np.nan)
    unit = np.full((len(poses), 2), np.nan)
    for i, p in enumerate(poses):
        if p.is_finite():
            t = math.radians(p.theta_deg)
            mid[i], unit[i] = (p.x, p.y), (math.cos(t), math.sin(t))
    half = 0.5 * length * unit
    return mid - half, mid + half


def _shape_reason(pose: Pose, rules: ContactRules) -> str | None:
    """Why the pose fails before any geometry (not finite, yaw out of range), or None."""
    if not pose.is_finite():
        return "pose is not finite"
    lo, hi = rules.yaw_min_deg, rules.yaw_max_deg
    if not (lo - _EPS <= pose.theta_deg <= hi + _EPS):
        return f"yaw {pose.theta_deg:.1f} deg outside [{lo:g}, {hi:g}]"
    return None


def _edge_reason(clear: float, rules: ContactRules) -> str | None:
    if clear < 0:
        return "contact leaves the film"
    if clear < rules.edge_clearance - _EPS:
        return f"contact {clear:.3g} from the edge (needs {rules.edge_clearance:g})"
    return None


def _near_reason(gaps: Sequence[float], name: str, rules: ContactRules) -> str | None:
    """Why the contact is too close to the first of a group (its ``gaps`` to each), or None."""
    for i, gap in enumerate(gaps):
        if gap < rules.min_separation - _EPS:
            return f"contact {gap:.3g} from {name} {i} (needs {rules.min_separation:g})"
    return None


def _gaps(a: np.ndarray, b: np.ndarray, others: Sequence[Pose], rules: ContactRules) -> list[float]:
    starts, stops = _endpoints(others, rules.contact_length)
    return segment_distance(a, b, starts, stops).tolist()


def check_contact(
    pose: Pose,
    region: Region,
    others: Sequence[Pose] = (),
    rules: ContactRules = DEFAULT_RULES,
    *,
    fixed: Sequence[Pose] = (),
) -> Verdict:
    """Check one contact against its film's region, the yaw range and other contacts.

    ``fixed`` are contacts already on the film (made earlier): the pose must clear them just
    as it clears ``others``; a failure names which. ``pose``, ``region`` and ``rules`` must
    share one length unit (see :meth:`ContactRules.in_units`).
    """
    reason = _shape_reason(pose, rules)
    if reason is None:
        a, b = pose.endpoints(rules.contact_length)
        reason = _edge_reason(region.clearance(a, b), rules)
    for group, name in ((fixed, "fixed contact"), (others, "contact")):
        if reason is None and group:
            reason = _near_reason(_gaps(a, b, group, rules), name, rules)
    return Verdict(reason is None, reason or "")


def check_contacts(
    poses: Sequence[Pose],
    region: Region,
    rules: ContactRules = DEFAULT_RULES,
    fixed: Sequence[Pose] = (),
) -> list[Verdict]:
    """Check a film's contacts in order: each must clear the ones accepted before it.

    Of two contacts that are too close, the earlier stays valid, as it would be measured first.
    ``fixed`` are contacts already on the film: every pose must clear them too; they are not
    judged themselves and get no verdict.
    """
    return check_films([(poses, region)], rules, [fixed])[0]


def check_films(
    films: Sequence[tuple[Sequence[Pose], Region]],
    rules: ContactRules = DEFAULT_RULES,
    fixed: Sequence[Sequence[Pose]] | None = None,
) -> list[list[Verdict]]:
    """:func:`check_contacts` of several films (their poses and region), with ``fixed[i]``
    on film ``i``: the same verdicts, each film's geometry in one vectorised pass and every
    film's contact gaps in one (a batch of k-contact films costs a few calls, not k per film).
    """
    fixed = fixed if fixed is not None else [()] * len(films)
    everyone = [[*poses, *held] for (poses, _), held in zip(films, fixed, strict=True)]
    starts, stops = _endpoints([p for group in everyone for p in group], rules.contact_length)
    first = np.cumsum([0] + [len(group) for group in everyone]).tolist()
    # Every gap a film's check can ask for: each pose against its earlier poses and the fixed.
    pairs = [(first[i] + j, first[i] + m)
             for i, ((poses, _), group) in enumerate(zip(films, everyone, strict=True))
             for j in range(len(poses)) for m in range(len(group)) if m < j or m >= len(poses)]
    gap: dict[tuple[int, int], float] = {}
    if pairs:
        one, two = np.array(pairs).T
        gap = dict(zip(pairs, segment_distance(starts[one], stops[one], starts[two],
                                               stops[two]).tolist(), strict=True))
    out = []
    for (poses, region), held, at in zip(films, fixed, first[:-1], strict=True):
        k = len(poses)
        a, b = starts[at : at + k], stops[at : at + k]
        reasons = [_shape_reason(p, rules) for p in poses]
        judged = [j for j in range(k) if reasons[j] is None]
        if judged:
            many = getattr(region, "clearances", None)
            clear = (many(a[judged], b[judged]).tolist() if many is not None
                     else [region.clearance(a[j], b[j]) for j in judged])
            for j, c in zip(judged, clear, strict=True):
                reasons[j] = _edge_reason(c, rules)
        accepted: list[int] = []
        verdicts = []
        for j in range(k):
            reason = reasons[j]
            if reason is None and held:
                reason = _near_reason([gap[at + j, at + k + f] for f in range(len(held))],
                                      "fixed contact", rules)
            if reason is None and accepted:
                reason = _near_reason([gap[at + j, at + m] for m in accepted], "contact", rules)
            if reason is None:
                accepted.append(j)
            verdicts.append(Verdict(reason is None, reason or ""))
        out.append(verdicts)
    return out
