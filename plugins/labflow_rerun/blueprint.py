"""The default Rerun layout: the slide beside the curves, the values and the trend."""

from __future__ import annotations

from typing import Any


def default_blueprint() -> Any:
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="/slide", name="slide (robot frame, mm)"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/curves", name="curves"),
                rrb.TimeSeriesView(origin="/values", name="values per contact"),
                rrb.Spatial2DView(origin="/trend", name="value against film metadata"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )
