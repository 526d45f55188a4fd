"""The report's figures (matplotlib, Agg backend): slide overview, per-film maps, trend, I-V.

Robot-frame figures are drawn as the camera sees the slide: X to the right, Y down.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from labflow.geometry import Pose
from labflow.protocols import Measurement

FLAG_COLOUR = "#d62728"
EXTRA_COLOUR = "#8c3cdc"  # an extra (adaptive) contact: violet, as in the Rerun view
_RELATIVE_SPAN = (0.5, 1.5)  # per-film maps: value / film median, clipped to this


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _extent(m: Mapping[str, Any]) -> tuple[float, float, float, float]:
    """imshow extent (left, right, bottom, top) of a map with Y down."""
    h, w = m["values"].shape
    s = m["mm_per_px"]
    x0, y0 = m["origin_mm"]
    return (x0 - s / 2, x0 + (w - 0.5) * s, y0 + (h - 0.5) * s, y0 - s / 2)


def _draw_outline(ax: Any, m: Mapping[str, Any]) -> None:
    """The film's mask in light grey, so a film without values still shows."""
    from matplotlib.colors import ListedColormap

    mask = np.asarray(m.get("mask", np.isfinite(m["values"])), bool)
    ax.imshow(np.where(mask, 1.0, np.nan), extent=_extent(m), cmap=ListedColormap(["0.85"]),
              vmin=0, vmax=1, interpolation="nearest", origin="upper")


def _draw_contacts(ax: Any, film: Mapping[str, Any], probe_mm: float, lw: float = 1.2) -> None:
    """Planned contacts in black, extra (adaptive) ones in their own colour; dotted red: not
    counted."""
    extra = film.get("adaptive") or [False] * len(film["poses"])
    for pose, v, more in zip(film["poses"], film["values"], extra, strict=True):
        a, b = Pose(*pose).endpoints(probe_mm)
        ok = v is not None and math.isfinite(v)
        colour = (EXTRA_COLOUR if more else "k") if ok else FLAG_COLOUR
        ax.plot([a[0], b[0]], [a[1], b[1]], color=colour, lw=lw,
                ls="-" if ok else ":", solid_capstyle="round")


def _positive_range(results: Sequence[Mapping[str, Any]]) -> tuple[float, float] | None:
    vals = np.concatenate([np.ravel(r["map"]["values"]) for r in results] or [np.zeros(0)])
    vals = vals[np.isfinite(vals) & (vals > 0)]
    if len(vals) == 0:
        return None
    return float(vals.min()), float(vals.max())


def slide_overview(results: Sequence[Mapping[str, Any]], path: Path, title: str, label: str,
                   probe_mm: float) -> Path:
    """Every film's map placed in the robot frame on one log colour scale, contacts on top;
    flagged films circled."""
    from matplotlib.colors import LogNorm, Normalize

    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 6.5), dpi=110)
    span = _positive_range(results)
    norm = LogNorm(*span) if span and span[1] > span[0] else Normalize()
    image = None
    for r in results:
        m = r["map"]
        _draw_outline(ax, m)
        image = ax.imshow(m["values"], extent=_extent(m), norm=norm, cmap="viridis",
                          interpolation="nearest", origin="upper")
        _draw_contacts(ax, r, probe_mm, lw=0.9)
        left, right, bottom, top = _extent(m)
        cx, cy = (left + right) / 2, (top + bottom) / 2
        ax.annotate(r["film"], (cx, top), xytext=(0, 2), textcoords="offset points",
                    ha="center", va="bottom", fontsize=7)
        if r["flagged"]:
            ax.add_patch(plt.Circle((cx, cy), 0.55 * max(right - left, bottom - top),
                                    fill=False, ec=FLAG_COLOUR, lw=1.5))
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Y (mm)")
    ax.set_aspect("equal")
    ax.autoscale()
    ax.margins(0.04)
    if ax.get_ylim()[0] < ax.get_ylim()[1]:
        ax.invert_yaxis()
    ax.set_title(title + "  (red circle: non-uniformity flag; violet: extra contact; dotted: "
                 "contact not counted)",
                 fontsize=9, pad=14)
    if image is not None:
        fig.colorbar(image, ax=ax, shrink=0.8, label=label)
    return _save(fig, path)


def film_grid(results: Sequence[Mapping[str, Any]], path: Path, title: str, trend_key: str,
              probe_mm: float) -> Path:
    """One panel per film at its layout position (metadata row/col when known): the map
    relative to the film's own median, so a low region stands out whatever the film's level."""
    from matplotlib.colors import Normalize

    plt = _plt()
    cells = _grid_cells(results)
    rows = max(r for r, _ in cells) + 1
    cols = max(c for _, c in cells) + 1
    fig, axes = plt.subplots(rows, cols, figsize=(1.6 * cols + 1.2, 1.7 * rows + 0.6),
                             dpi=110, squeeze=False, layout="constrained")
    for ax in axes.flat:
        ax.set_axis_off()
    norm = Normalize(*_RELATIVE_SPAN)
    image = None
    for r, (i, j) in zip(results, cells, strict=True):
        ax = axes[i][j]
        ax.set_axis_on()
        ax.set_xticks([])
        ax.set_yticks([])
        m = r["map"]
        if r["median"]:
            image = ax.imshow(m["values"] / r["median"], extent=_extent(m), norm=norm,
                              cmap="RdBu", interpolation="nearest", origin="upper")
        else:
            _draw_outline(ax, m)
            ax.text(0.5, 0.5, "no value", transform=ax.transAxes, ha="center", va="center",
                    fontsize=7, color="0.3")
        _draw_contacts(ax, r, probe_mm)
        ax.set_aspect("equal")
        key = r["metadata"].get(trend_key)
        sub = f"{trend_key} {key:.2f}" if isinstance(key, int | float) else ""
        ax.set_title(f"{r['film']}  n={r['n']}\n{sub}", fontsize=7)
        if r["flagged"]:
            for side in ax.spines.values():
                side.set_edgecolor(FLAG_COLOUR)
                side.set_linewidth(2.5)
    fig.suptitle(title + "  (map / film median; red frame: flagged; violet: extra contact)",
                 fontsize=9)
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.6, label="value / film median")
    return _save(fig, path)


def _grid_cells(results: Sequence[Mapping[str, Any]]) -> list[tuple[int, int]]:
    """Each film's (row, col): from its metadata when every film has a distinct one."""
    cells = []
    for r in results:
        meta = r["metadata"]
        if not (isinstance(meta.get("row"), int) and isinstance(meta.get("col"), int)):
            break
        cells.append((meta["row"], meta["col"]))
    if len(cells) == len(results) and len(set(cells)) == len(cells):
        rows, cols = (max(c[k] for c in cells) + 1 for k in (0, 1))
        if len(cells) >= 0.5 * rows * cols:  # a sparse layout would be mostly blank panels
            return cells
    cols = max(1, math.ceil(math.sqrt(len(results) * 1.4)))
    return [divmod(k, cols) for k in range(len(results))]


def trend_figure(slides: Mapping[str, Mapping[str, Any]], path: Path, label: str) -> Path:
    """Every counted contact against the trend key, per-film medians as diamonds; flagged
    films' medians in red. One colour per slide when there are several."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    key = "key"
    for n, (batch, result) in enumerate(slides.items()):
        key = result["trend"]["key"]
        colour = f"C{n % 10}" if len(slides) > 1 else "0.55"
        films = {r["film"]: r for r in result["films"]}
        xs, ys = [], []
        for x, _, fid in result["trend"]["points"]:
            vals = [v for v in films[fid]["values"] if v is not None and math.isfinite(v)]
            xs += [x] * len(vals)
            ys += vals
        name = f"slide {batch}: " if len(slides) > 1 else ""
        ax.scatter(xs, ys, s=10, color=colour, alpha=0.6, label=f"{name}contacts")
        pts = result["trend"]["points"]
        flagged = [films[p[2]]["flagged"] for p in pts]
        rho = result["trend"]["spearman"]
        ax.scatter([p[0] for p, f in zip(pts, flagged, strict=True) if not f],
                   [p[1] for p, f in zip(pts, flagged, strict=True) if not f],
                   marker="D", s=28, color="k", label=f"{name}film medians"
                   + (f" (Spearman {rho:.3f})" if rho is not None else ""))
        if any(flagged):
            ax.scatter([p[0] for p, f in zip(pts, flagged, strict=True) if f],
                       [p[1] for p, f in zip(pts, flagged, strict=True) if f],
                       marker="D", s=28, color=FLAG_COLOUR, label=f"{name}flagged films")
    if all(v > 0 for r in slides.values() for p in r["trend"]["points"] for v in [p[1]]):
        ax.set_yscale("log")
    ax.set_xlabel(key)
    ax.set_ylabel(label)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{label} against {key}", fontsize=10)
    return _save(fig, path)


def curves_along(m: Measurement, x_array: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``x_array`` and the arrays of its length, in ascending x (an adaptive sweep stores its
    points in the order it took them, coarse to fine); with ``i_dark`` and ``i_light`` also
    their difference."""
    x = np.asarray(m.arrays[x_array], float)
    order = np.argsort(x, kind="stable")
    curves = {k: np.asarray(v, float)[order] for k, v in m.arrays.items()
              if k != x_array and np.shape(v) == x.shape}
    if "i_dark" in curves and "i_light" in curves:
        curves["i_light - i_dark"] = curves["i_light"] - curves["i_dark"]
    return x[order], curves


def iv_figure(contacts: Sequence[Measurement], path: Path, x_array: str, value_field: str,
              units: Mapping[str, str]) -> Path:
    """The stored arrays of a few contacts against ``x_array``; with ``i_dark`` and
    ``i_light`` also their difference, the photocurrent."""
    plt = _plt()
    n = len(contacts)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.4 * rows), dpi=110,
                             squeeze=False, layout="constrained")
    for ax in axes.flat[n:]:
        ax.set_axis_off()
    for ax, m in zip(axes.flat, contacts, strict=False):
        x, curves = curves_along(m, x_array)
        for name, y in curves.items():
            ax.plot(x, y, lw=1.2, label=name, ls="--" if " - " in name else "-")
        v = m.fields.get(value_field)
        ax.set_title(f"{m.film} contact {m.pose_index}: {value_field} = {v:.3g} "
                     f"{units.get(value_field, '')}", fontsize=9)
        ax.set_xlabel(f"{x_array} ({units.get(x_array, '')})")
        stored = [k for k in curves if k in m.arrays]
        ax.set_ylabel(f"{', '.join(stored)} ({units.get(stored[0], '') if stored else ''})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, bbox_inches="tight")
    _plt().close(fig)
    return path
