"""Adaptive contacts in the measure stage: a contact policy's extra contacts are kept before
they are measured, measured once (across a resume too), re-planned, and counted.

The runs use the demo lab with a contact policy from a test plugin (a real pluggy plugin), so
the policy's answer is known; the built-in policies are in tests/adaptive/.
"""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from labflow import hookimpl
from labflow.engine import State
from labflow.geometry import Pose
from labflow.recipe import RecipeError
from labflow.store import Store

STAGES = """  - {stage: demo-targets, params: {k: 2, radius_mm: 8}}
  - {stage: measure, params: {adaptive: %s}}"""
ADAPTIVE = "{policy: above-below, max_extra: 3, options: {films: [A1, B2]}}"


class AboveBelow:
    """Asks for three poses on the films it is told: above and below the centre, and one
    far outside the film (which the stage must drop)."""

    def __init__(self, films: list[str] = ()) -> None:
        self.films = set(films)
        self.seen: list[tuple[str, int]] = []

    def extra_contacts(self, evidence, place, max_extra):
        film = evidence.film
        self.seen.append((film.id, len(evidence.measurements)))
        if film.id not in self.films:
            return []
        cx, cy = film.centroid
        return [Pose(cx, cy + 4, 0.0), Pose(cx + 100, cy, 0.0), Pose(cx, cy - 4, 0.0)]


class Poses:
    """A tiny analyser: which contacts each film's analysis, and the slide's, were given."""

    def analyse_film(self, film, measurements):
        return {"poses": sorted(m.pose_index for m in measurements)}

    def analyse(self, films, measurements):
        return {"contacts": len(measurements)}


class Events:
    seen: list = []

    def __init__(self, run, **_):
        pass

    def handle(self, event):
        if event.kind in ("film_analysis", "slide_analysis"):
            Events.seen.append(event)

    def close(self):
        pass


class PolicyPlugin:
    """Registers the policy; keeps every stored measurement, and stops the run (as a second
    Ctrl-C would) once contact ``stop_at`` (film, index) is stored."""

    def __init__(self, stop_at: tuple[str, int] | None = None) -> None:
        self.made: list[AboveBelow] = []
        self.stored: list = []
        self.stop_at, self.engine = stop_at, None

    @hookimpl
    def labflow_measurement_stored(self, run, measurement):
        self.stored.append(measurement)
        if (measurement.film, measurement.pose_index) == self.stop_at:
            self.engine.stop_now()

    @hookimpl
    def labflow_register_contact_policies(self):
        def factory(**options):
            policy = AboveBelow(**options)
            self.made.append(policy)
            return policy
        return {"above-below": factory}

    @hookimpl
    def labflow_register_analysers(self):
        return {"poses": Poses}

    @hookimpl
    def labflow_register_sinks(self):
        return {"events": Events}


def rows(run_dir, sql):
    db = sqlite3.connect(run_dir / "store.sqlite")
    try:
        return db.execute(sql).fetchall()
    finally:
        db.close()


def test_a_policy_from_a_plugin_adds_contacts_on_the_films_it_asks_for(
        run_recipe, small_demo, tmp_path):
    plugin = PolicyPlugin()
    outcome, engine = run_recipe(small_demo(stages=STAGES % ADAPTIVE), extra=[plugin])
    s = outcome.summary
    assert outcome.state is State.FINISHED, s.get("error")
    # Six films x 2 planned, plus two kept of three asked for on each of A1 and B2.
    assert (s["planned"], s["extra_contacts"], s["measurements"]) == (16, 4, 16)
    assert s["measurements"] + s["skipped"] + s["unplaced"] + s["pending"] == s["planned"]
    (policy,) = plugin.made
    # Asked once per film, when its two planned contacts were in.
    assert sorted(policy.seen) == sorted((f, 2) for f in ["A1", "A2", "A3", "B1", "B2", "B3"])
    extra = rows(tmp_path / "run", "SELECT film, idx FROM targets WHERE status = 'extra'")
    assert sorted(extra) == [("A1", 2), ("A1", 3), ("B2", 2), ("B2", 3)]
    # Marked as they were stored, and in what the store gives back.
    assert sorted((m.film, m.pose_index) for m in plugin.stored if m.adaptive) == sorted(extra)
    store = Store(tmp_path / "run")
    marked = [(r["film"], r["pose"]) for r in store.measurements() if r["adaptive"]]
    objects = [(m.film, m.pose_index) for m in store.measurement_objects() if m.adaptive]
    store.close()
    assert sorted(marked) == sorted(objects) == sorted(extra)
    # Inside the film and clear of its other contacts: above and below the centre.
    for m in plugin.stored:
        if m.adaptive:
            film = next(f for f in engine.graph.layout if f.id == m.film)
            assert abs(m.pose.x - (10 + 10 * (film.col or 0))) < 1e-9
            assert abs(abs(m.pose.y - (10 + 10 * (film.row or 0))) - 4) < 1e-9


def test_a_film_with_extras_is_analysed_once_with_them_and_the_slide_after(
        run_recipe, small_demo):
    Events.seen.clear()
    text = small_demo(stages=STAGES % ADAPTIVE, sinks="{plugin: events}")
    outcome, _ = run_recipe(text + "analysis:\n  - {plugin: poses}\n", extra=[PolicyPlugin()])
    assert outcome.state is State.FINISHED, outcome.summary.get("error")
    films = {e.data["film"]: e.data["poses"] for e in Events.seen if e.kind == "film_analysis"}
    assert len([e for e in Events.seen if e.kind == "film_analysis"]) == len(films) == 6
    assert films["A1"] == films["B2"] == [0, 1, 2, 3]
    assert films["A2"] == [0, 1]
    (slide,) = [e for e in Events.seen if e.kind == "slide_analysis"]
    assert slide.data["contacts"] == 16 and Events.seen[-1] is slide


def test_extra_contacts_kept_before_a_stop_are_measured_once_on_resume(
        run_recipe, small_demo, tmp_path):
    text = small_demo(stages=STAGES % ADAPTIVE)
    run_dir = tmp_path / "run"
    plugin = PolicyPlugin(stop_at=("A1", 1))
    stopped, _ = run_recipe(text, extra=[plugin], run_dir=run_dir,
                            setup=lambda e: setattr(plugin, "engine", e))
    s = stopped.summary
    assert stopped.state is State.STOPPED
    # A1's extras were kept when its last planned contact was stored, none measured yet.
    assert s["extra_contacts"] == 2 and s["pending"] > 0
    assert rows(run_dir, "SELECT COUNT(*) FROM measurements WHERE film = 'A1' AND idx >= 2"
                ) == [(0,)]
    resumed, _ = run_recipe(text, extra=[PolicyPlugin()], run_dir=run_dir, resume=True)
    r = resumed.summary
    assert resumed.state is State.FINISHED, r.get("error")
    assert (r["planned"], r["extra_contacts"], r["measurements"], r["pending"]) == (16, 4, 16, 0)
    # Each contact exactly once; A1's extras in the second session.
    per_contact = rows(run_dir, "SELECT film, idx, COUNT(*), MAX(session) FROM measurements "
                                "GROUP BY film, idx")
    assert len(per_contact) == 16 and all(n == 1 for _, _, n, _ in per_contact)
    assert {(f, i): sess for f, i, _, sess in per_contact}[("A1", 2)] == 2


def test_a_bad_policy_name_is_one_clear_line(run_recipe, small_demo):
    text = small_demo(stages=STAGES % "{policy: dissagreement}")
    with pytest.raises(RecipeError) as err:
        run_recipe(text)
    message = str(err.value)
    assert "unknown contact policy 'dissagreement'" in message
    assert "did you mean 'disagreement'" in message
    assert "\n" not in message.strip() and "Error" not in message


def test_on_the_simulated_lab_only_disagreeing_films_get_extras_inside_and_clear(
        tmp_path, small_slide_recipe, run_recipe):
    """The photoconductivity recipe on an 8-film slide, with the disagreement policy: the
    extras are placed by the SDCNN beside the film's contacts and re-planned by the planner."""
    from labflow.geometry import DEFAULT_RULES, check_contact

    text = small_slide_recipe("photoconductivity.yaml", tmp_path, {
        "time_scale: 1000": "time_scale: 1000000",
        "{stage: measure}": "{stage: measure, params: {adaptive: "
                            "{policy: disagreement, max_extra: 2, options: {rel_spread: 0.3}}}}",
    }).read_text()
    outcome, _ = run_recipe(text)
    s = outcome.summary
    assert outcome.state is State.FINISHED, s.get("error")
    assert s["measurements"] + s["skipped"] + s["unplaced"] + s["pending"] == s["planned"]
    assert s["planned"] == 3 * 8 + s["extra_contacts"]
    store = Store(tmp_path / "run")
    by_film: dict[str, list] = {}
    for m in store.measurement_objects():
        by_film.setdefault(m.film, []).append(m)
    regions = {f.id: f.region for _, f in store.film_objects()}
    store.close()
    assert len(regions) == 8 and s["extra_contacts"] > 0
    got_extras = set()
    for film, ms in by_film.items():
        first = [m for m in ms if not m.adaptive]
        extras = [m for m in ms if m.adaptive]
        g = np.array([m.fields["g_ph_S"] for m in first if m.status == "measured"])
        disagrees = len(g) < 2 or (g.max() - g.min()) / np.median(g) > 0.3
        assert bool(extras) == disagrees, (film, g)
        assert len(extras) <= 2 and all(m.pose_index >= 3 for m in extras)
        for i, m in enumerate(extras):  # on the film, clear of every other contact there
            others = [o.pose for o in ms if o is not m]
            assert check_contact(m.pose, regions[film], others, DEFAULT_RULES), (film, i)
        if extras:
            got_extras.add(film)
    assert 0 < len(got_extras) < len(by_film)


def test_a_film_left_undecided_by_a_kill_is_decided_on_resume_and_its_extras_measured(
        run_recipe, small_demo, tmp_path):
    text = small_demo(stages=STAGES % ADAPTIVE)
    run_dir = tmp_path / "run"
    plugin = PolicyPlugin(stop_at=("A1", 1))
    run_recipe(text, extra=[plugin], run_dir=run_dir,
               setup=lambda e: setattr(plugin, "engine", e))
    # As if the process died between committing A1's last planned contact and its decision.
    db = sqlite3.connect(run_dir / "store.sqlite")
    db.execute("DELETE FROM targets WHERE status = 'extra'")
    db.execute("DELETE FROM meta WHERE key LIKE 'adaptive/%'")
    db.commit()
    db.close()
    again = PolicyPlugin()
    resumed, _ = run_recipe(text, extra=[again], run_dir=run_dir, resume=True)
    r = resumed.summary
    assert resumed.state is State.FINISHED, r.get("error")
    assert (r["planned"], r["extra_contacts"], r["measurements"], r["pending"]) == (16, 4, 16, 0)
    assert ("A1", 2) in again.made[0].seen  # asked again, with what was committed before
    per_contact = rows(run_dir, "SELECT film, idx, COUNT(*) FROM measurements GROUP BY film, idx")
    assert len(per_contact) == 16 and all(n == 1 for _, _, n in per_contact)


@pytest.mark.parametrize("adaptive, message", [
    ("{policy: disagreement, options: {rel_sprad: 0.2}}",
     "pipeline[1].params.adaptive.options.rel_sprad: contact_policy 'disagreement' has no "
     "parameter 'rel_sprad' (did you mean 'rel_spread'?)"),
    ("{policy: disagreement, predictor: refine, predictor_options: {step: 2}}",
     "pipeline[1].params.adaptive.predictor_options.step: pose_predictor 'refine' has no "
     "parameter 'step' (did you mean 'steps'?)"),
])
def test_a_bad_option_is_refused_in_one_line_before_anything_opens(
        run_recipe, small_demo, adaptive, message):
    # The recipe check (labflow check, and every run's load) knows each plugin's options.
    with pytest.raises(RecipeError) as refused:
        run_recipe(small_demo(stages=STAGES % adaptive))
    assert str(refused.value).endswith(message), refused.value
    assert "\n" not in str(refused.value)
