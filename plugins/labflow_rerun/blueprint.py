"""The default Rerun layout: the slide, the curves and the trend side by side."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def default_blueprint(
    curves: Sequence[str] = (), trend: str = "trend", curve_timeline: str | None = None
) -> Any:
    """Slide (image, outlines, contacts, path, probe, maps) | one plot per curve | the trend.

    ``curves`` names the logged curves (``/curves/<name>``); without any, one view shows all.
    With a ``curve_timeline`` (the curves' x axis) that timeline starts active, since Rerun
    plots against the active timeline; the per-contact values, on ``measurement``, then live in
    a tab behind the trend.
    """
    import rerun.blueprint as rrb

    whole = rrb.TimeRange(rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.infinite())
    curve_views = [  # the whole sweep, not a window near the live cursor
        rrb.TimeSeriesView(
            origin=f"/curves/{name}", name=name, axis_x=rrb.TimeAxis(view_range=whole)
        )
        for name in curves
    ]
    trend_view = rrb.Spatial2DView(origin="/trend", name=trend)
    values_view = rrb.TimeSeriesView(origin="/values", name="value per contact")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/slide", name="slide (robot frame, mm)"),
            rrb.Vertical(*(curve_views or [rrb.TimeSeriesView(origin="/curves", name="curves")])),
            rrb.Tabs(trend_view, values_view)
            if curve_timeline
            else rrb.Vertical(trend_view, values_view, row_shares=[3, 2]),
            column_shares=[5, 3, 3],
        ),
        rrb.TimePanel(state="collapsed", timeline=curve_timeline or "measurement"),
        collapse_panels=True,
    )
