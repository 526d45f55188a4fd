"""The default Rerun layout: the slide, the curves and the trend side by side."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def default_blueprint(
    curves: Mapping[str, str] | None = None,
    trend_axes: tuple[str, str] = ("x", "value"),
    curve_timeline: str | None = None,
    values: str = "value",
) -> Any:
    """Slide (image, outlines, contacts, path, probe, maps) | one plot per curve | the trend.

    ``curves`` maps each logged curve (``/curves/<name>``) to its axis title, unit included
    (``i_dark (A)``); without any, one view shows all. A plot's title names both of its axes,
    since a time-series view has no axis titles of its own: ``i_dark (A) vs voltage (mV)``.
    With a ``curve_timeline`` (the curves' x axis) that timeline starts active, since Rerun
    plots against the active timeline; the per-contact values, on ``measurement``, then live in
    a tab behind the trend.

    The trend is a 2-D view drawn as a plot: +Y up, and rulers along its bottom and left edges
    titled by ``trend_axes`` (x, y). Unlike a time-series view it needs no timeline of its own,
    so it shows beside the curves live.
    """
    import rerun.blueprint as rrb

    whole = rrb.TimeRange(rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.infinite())
    x_title = curve_timeline or "x"
    curve_views = [  # the whole sweep, not a window near the live cursor
        rrb.TimeSeriesView(
            origin=f"/curves/{name}",
            name=f"{title} vs {x_title}",
            axis_x=rrb.TimeAxis(view_range=whole),
        )
        for name, title in (curves or {}).items()
    ]
    x_name, y_name = trend_axes
    trend_view = rrb.Spatial2DView(
        origin="/trend",
        name=f"{y_name} vs {x_name}",
        rulers=rrb.Rulers(True, name_x=x_name, name_y=y_name),
    )
    values_view = rrb.TimeSeriesView(origin="/values", name=f"{values} vs measurement")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(
                origin="/slide",
                name="slide (robot frame, mm)",
                rulers=rrb.Rulers(True, name_x="x (mm)", name_y="y (mm)"),
            ),
            rrb.Vertical(*(curve_views or [rrb.TimeSeriesView(origin="/curves", name="curves")])),
            rrb.Tabs(trend_view, values_view)
            if curve_timeline
            else rrb.Vertical(trend_view, values_view, row_shares=[3, 2]),
            column_shares=[5, 3, 3],
        ),
        rrb.TimePanel(state="collapsed", timeline=curve_timeline or "measurement"),
        collapse_panels=True,
    )
