"""Built-in contact policies: extra contacts where a film's first ones leave doubt.

``disagreement`` (the film's contacts disagree beyond the noise), ``coverage`` (much of the
film is far from every contact), ``trend`` (the film is off the slide's trend) and ``any`` (the
first of those that fires). See docs/analysis.md, "Adaptive contacts".
"""

from __future__ import annotations

from labflow import hookimpl
from labflow_adaptive.policies import (
    AnyPolicy,
    CoveragePolicy,
    DisagreementPolicy,
    TrendPolicy,
)


@hookimpl
def labflow_register_contact_policies() -> dict:
    return {
        "disagreement": DisagreementPolicy,
        "coverage": CoveragePolicy,
        "trend": TrendPolicy,
        "any": AnyPolicy,
    }
