"""``labflow report DIR``: figures and a one-page HTML summary of a finished run.

The analysis is recomputed from the run's store with the ``film-maps`` analyser, so a report
can be redrawn with other settings (kernel width, thresholds) without measuring again. Output
goes to ``DIR/report/`` (or ``--out``): ``slide_<batch>.png``, ``films_<batch>.png``,
``trend.png``, ``iv.png`` (when the run stored arrays) and ``report.html``.
"""

from __future__ import annotations

import argparse
import html
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from labflow.errors import UsageError, first_problem
from labflow.protocols import Measurement


class ReportCommand:
    help = "write PNG figures and a one-page HTML summary of a finished run"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("dir", metavar="DIR", help="a run directory (labflow run --out)")
        parser.add_argument("--out", help="where to write (default DIR/report)")
        parser.add_argument("--value-field", default="g_ph_S", help="measurement field to map")
        parser.add_argument("--trend-key", default="composition", help="film metadata key")
        parser.add_argument("--sigma-mm", type=float, default=1.0, help="Gaussian kernel width")
        parser.add_argument("--x-array", default="voltage", help="x axis of the I-V figure")
        parser.add_argument("--curves", type=int, default=4, help="contacts in the I-V figure")

    def run(self, args: argparse.Namespace) -> int:
        from pydantic import ValidationError

        from labflow_maps.analyser import FilmMaps
        from labflow_maps.loader import load_run

        try:
            analyser = FilmMaps(value_field=args.value_field, trend_key=args.trend_key,
                                sigma_mm=args.sigma_mm)
        except ValidationError as exc:
            raise UsageError(f"report: {first_problem(exc)}") from None
        data = load_run(args.dir, with_arrays=True)
        schema = (data.meta.get("schema") or {}).get("fields", {})
        if schema and args.value_field not in schema:
            raise UsageError(f"{args.dir}: its measurements have no field '{args.value_field}' "
                             f"(they have {', '.join(sorted(schema))}; "
                             "choose one with --value-field)")
        out = Path(args.out) if args.out else Path(args.dir) / "report"
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(f"cannot write {out}: {exc.strerror}") from None
        slides = {b: analyser.analyse(data.films[b], data.measurements[b]) for b in data.batches}
        page = write_report(data, slides, out, analyser, args)
        print(f"report: {page}")
        return 0


def write_report(data: Any, slides: Mapping[str, Mapping[str, Any]], out: Path, analyser: Any,
                 args: argparse.Namespace) -> Path:
    """Every figure, then the page that shows them."""
    from labflow_maps import figures

    p = analyser.p
    units = _units(data.meta.get("schema") or {})
    label = f"{p.value_field} ({units[p.value_field]})" if units.get(p.value_field) \
        else p.value_field
    name = data.meta.get("name") or data.run_dir.name
    images: list[tuple[str, str]] = []
    for batch, result in slides.items():
        where = f"{name}, slide {batch}"
        images.append((f"Slide {batch}: maps in the robot frame", figures.slide_overview(
            result["films"], out / f"slide_{batch}.png", where, label, p.probe_mm).name))
        images.append((f"Slide {batch}: each film against its own median", figures.film_grid(
            result["films"], out / f"films_{batch}.png", where, p.trend_key, p.probe_mm).name))
    if any(r["trend"]["points"] for r in slides.values()):
        images.append((f"{p.value_field} against {p.trend_key}",
                       figures.trend_figure(slides, out / "trend.png", label).name))
    contacts = pick_contacts([m for ms in data.measurements.values() for m in ms],
                             p.value_field, args.x_array, args.curves)
    if contacts:
        images.append(("I-V curves of a few contacts (lowest to highest value)",
                       figures.iv_figure(contacts, out / "iv.png", args.x_array, p.value_field,
                                         units).name))
    page = out / "report.html"
    page.write_text(render_html(data, slides, images, p, units))
    return page


def pick_contacts(measurements: Sequence[Measurement], field: str, x_array: str, n: int
                  ) -> list[Measurement]:
    """Up to ``n`` counted contacts with stored arrays, spread from lowest to highest value."""
    from labflow_maps.analyser import usable_value

    have = [m for m in measurements
            if x_array in m.arrays and len(m.arrays) > 1 and math.isfinite(usable_value(m, field))]
    if not have or n < 1:
        return []
    have.sort(key=lambda m: usable_value(m, field))
    picks = sorted({round(i * (len(have) - 1) / max(n - 1, 1)) for i in range(n)})
    return [have[i] for i in picks]


def _units(schema: Mapping[str, Any]) -> dict[str, str]:
    units = {}
    for kind in ("fields", "arrays"):
        for k, spec in (schema.get(kind) or {}).items():
            units[k] = spec.get("unit", "")
    return units


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


_CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em auto; max-width: 1100px; color: #222; }
h1 { font-size: 1.4em; margin-bottom: 0.2em; } h2 { font-size: 1.1em; margin-top: 1.6em; }
.note { color: #666; } .flag { color: #c0392b; font-weight: 600; }
table { border-collapse: collapse; font-size: 12px; }
td, th { padding: 2px 8px; border-bottom: 1px solid #ddd; text-align: right; }
td:first-child, th:first-child, th:last-child, td.reason { text-align: left; }
figure { margin: 1em 0; } img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #555; font-size: 12px; }
"""


def render_html(data: Any, slides: Mapping[str, Mapping[str, Any]],
                images: Sequence[tuple[str, str]], p: Any, units: Mapping[str, str]) -> str:
    """The one-page summary: run facts, per-slide trend and flags, figures, film table."""
    esc = html.escape
    s = data.summary
    name = data.meta.get("name") or data.run_dir.name
    facts = [("run", str(data.run_dir)), ("state", s.get("state", "")),
             ("measurements", s.get("measurements")), ("valid", s.get("valid")),
             ("films", s.get("films")), ("simulated s", s.get("sim_s")),
             ("wall s", s.get("wall_s")), ("per hour", s.get("per_hour"))]
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>labflow report: "
             f"{esc(name)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{esc(name)}</h1>",
             "<p>" + " &middot; ".join(f"{esc(k)}: <b>{esc(_fmt(v))}</b>" for k, v in facts
                                       if v not in (None, "")) + "</p>",
             f"<p class='note'>Maps: Gaussian-weighted average of the contact values "
             f"(kernel {p.sigma_mm:g} mm, distance to each {p.probe_mm:g} mm contact segment); "
             f"spread: median absolute deviation. Flag: a contact below {p.within_ratio:g}x "
             f"the film's upper half of contacts and below {p.confirm_ratio:g}x the slide's trend "
             f"against {esc(p.trend_key)}, or the lowest below {p.trend_ratio:g}x that "
             f"trend.</p>"]
    rough = [r["film"] for res in slides.values() for r in res["films"] if r["map"]["approximate"]]
    if rough:
        parts.append(f"<p class='note'>The store kept no outline of {len(rough)} film(s) "
                     f"({esc(', '.join(rough[:10]))}{', ...' if len(rough) > 10 else ''}): "
                     "their maps are drawn over a disc around their contacts.</p>")
    for batch, result in slides.items():
        rho = result["trend"]["spearman"]
        flagged = [r for r in result["films"] if r["flagged"]]
        parts.append(f"<h2>Slide {esc(batch)}</h2><p>Spearman correlation of film medians "
                     f"with {esc(p.trend_key)}: <b>{esc(_fmt(rho))}</b> over "
                     f"{len(result['trend']['points'])} films. Flagged: "
                     + (", ".join(f"<span class='flag'>{esc(r['film'])}</span>"
                                  for r in flagged) or "none") + ".</p>")
    for caption, src in images:
        parts.append(f"<figure><img src='{esc(src)}' alt='{esc(caption)}'>"
                     f"<figcaption>{esc(caption)}</figcaption></figure>")
    unit = units.get(p.value_field, "")
    unit = f" ({unit})" if unit else ""
    head = ["slide", "film", p.trend_key, "n", f"median{unit}", f"MAD{unit}", "flag"]
    parts.append("<h2>Films</h2><table><tr>" + "".join(f"<th>{esc(h)}</th>" for h in head)
                 + "</tr>")
    for batch, result in slides.items():
        for r in result["films"]:
            cells = [batch, r["film"], r["metadata"].get(p.trend_key), r["n"], r["median"],
                     r["spread"]]
            row = "".join(f"<td>{esc(_fmt(c))}</td>" for c in cells)
            reason = f"<td class='reason flag'>{esc(r['flag_reason'])}</td>" if r["flagged"] \
                else "<td class='reason'></td>"
            parts.append(f"<tr>{row}{reason}</tr>")
    parts.append("</table></body></html>")
    return "\n".join(parts)
