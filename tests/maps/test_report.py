"""``labflow report`` on a real small run, and on directories that are not runs."""

from __future__ import annotations

import re
import struct

import pytest

from labflow.cli import main
from labflow.store import Store
from labflow_maps.analyser import FilmMaps
from labflow_maps.loader import load_run


def _png_size(path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    return struct.unpack(">II", head[16:24])


def test_the_report_writes_its_figures_and_a_page_that_shows_them(small_run, capsys):
    run_dir, planned = small_run
    assert main(["report", str(run_dir)]) == 0
    out = run_dir / "report"
    assert capsys.readouterr().out.strip() == f"report: {out / 'report.html'}"
    for name in ("slide_0.png", "films_0.png", "trend.png", "iv.png"):
        w, h = _png_size(out / name)
        assert w >= 400 and h >= 300, name
    page = (out / "report.html").read_text()
    sources = re.findall(r"<img src='([^']+)'", page)
    assert sorted(sources) == ["films_0.png", "iv.png", "slide_0.png", "trend.png"]
    for fid in {p["film"] for p in planned}:
        assert f"<td>{fid}</td>" in page
    assert "kept no outline" not in page  # the store kept the films' outlines


def test_the_run_s_defect_film_is_the_one_flagged(small_run):
    run_dir, planned = small_run
    data = load_run(run_dir)
    result = FilmMaps().analyse(data.films["0"], data.measurements["0"])
    assert not any(r["map"]["approximate"] for r in result["films"])
    defect = {p["film"] for p in planned if p["defect"]}
    assert {r["film"] for r in result["films"] if r["flagged"]} == defect
    assert result["trend"]["spearman"] >= 0.8  # five clean films and one low one


def test_the_report_can_go_elsewhere(small_run, tmp_path):
    run_dir, _ = small_run
    assert main(["report", str(run_dir), "--out", str(tmp_path / "r"), "--curves", "0"]) == 0
    assert (tmp_path / "r" / "report.html").is_file()
    assert not (tmp_path / "r" / "iv.png").exists()


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


@pytest.mark.parametrize("case, message", [
    ("missing", "no such directory"),
    ("file", "not a directory"),
    ("not-a-run", "not a labflow run directory"),
    ("empty-run", "the run has no measurements"),
    ("corrupt", "store.sqlite is damaged"),  # the store names the file and how to recover it
])
def test_a_bad_directory_gets_one_clear_line(tmp_path, capsys, case, message):
    target = tmp_path / case
    if case == "file":
        target.write_text("x")
    elif case == "not-a-run":
        target.mkdir()
    elif case == "empty-run":
        Store(target).close()
    elif case == "corrupt":
        target.mkdir()
        (target / "store.sqlite").write_bytes(b"not a database" * 100)
    assert main(["report", str(target)]) == 1
    assert message in _one_line_error(capsys)
    assert not (target / "report").exists()


def test_an_unknown_value_field_is_named(small_run, capsys, tmp_path):
    run_dir, _ = small_run
    assert main(["report", str(run_dir), "--value-field", "g_pH", "--out", str(tmp_path)]) == 1
    err = _one_line_error(capsys)
    assert "no field 'g_pH'" in err and "choose one with --value-field" in err


def test_a_two_slide_store_gets_a_figure_pair_per_slide(tmp_path, disc_film, reading,
                                                        three_contacts):
    from labflow.protocols import FieldSpec, MeasurementSchema

    store = Store(tmp_path / "two")
    store.set_meta(name="two-slides")
    store.save_schema(MeasurementSchema(fields={"g_ph_S": FieldSpec("float", "S")}))
    for batch in ("0", "1"):
        films = [disc_film(f"A{i}", centre=(10.0 + 10 * i, 20.0), metadata={"composition": i / 4})
                 for i in range(5)]
        store.record_films(batch, films)
        for i, film in enumerate(films):
            for j, pose in enumerate(three_contacts(film.centroid)):
                low = batch == "1" and i == 2 and j == 0
                value = 1e-8 * 2**i * (0.4 if low else 1.0)
                store.record(batch, reading(film.id, j, pose, value))
    store.close()
    assert main(["report", str(tmp_path / "two")]) == 0
    out = tmp_path / "two" / "report"
    assert {p.name for p in out.glob("*.png")} == {
        "slide_0.png", "films_0.png", "slide_1.png", "films_1.png", "trend.png"}
    page = (out / "report.html").read_text()
    assert page.count("<h2>Slide ") == 2
    assert "iv.png" not in page  # no arrays stored, so no I-V figure
    assert re.search(r"<h2>Slide 0</h2><p>Spearman[^<]*<b>1</b>[^<]*Flagged: none\.", page)
    assert re.search(r"<h2>Slide 1</h2><p>Spearman[^<]*<b>1</b>[^<]*Flagged: "
                     r"<span class='flag'>A2</span>\.", page)


def test_extra_contacts_are_drawn_in_their_own_colour(disc_film, three_contacts):
    import dataclasses

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_hex

    from labflow.protocols import Measurement
    from labflow_maps.figures import EXTRA_COLOUR, _draw_contacts

    film = disc_film()
    ms = [Measurement("F", i, p, "measured", True, fields={"g_ph_S": 1.0})
          for i, p in enumerate(three_contacts())]
    ms[2] = dataclasses.replace(ms[2], adaptive=True)  # a contact policy's extra contact
    result = FilmMaps().analyse_film(film, ms)
    assert result["adaptive"] == [False, False, True]
    fig, ax = plt.subplots()
    _draw_contacts(ax, result, 4.5)
    colours = [to_hex(line.get_color()) for line in ax.lines]
    plt.close(fig)
    assert colours == ["#000000", "#000000", EXTRA_COLOUR]


def test_iv_curves_are_drawn_in_ascending_voltage_whatever_order_they_were_taken():
    # The adaptive sweep stores its points coarse to fine; a line through them in that order
    # would zigzag across the plot.
    import numpy as np

    from labflow.protocols import Measurement, Pose
    from labflow_maps.figures import curves_along

    v = np.array([0.0, -40.0, 40.0, -20.0, 20.0])
    m = Measurement("A1", 0, Pose(0, 0, 0), "measured", True,
                    arrays={"voltage": v, "i_dark": 2 * v, "i_light": 3 * v})
    x, curves = curves_along(m, "voltage")
    assert list(x) == sorted(v)
    assert list(curves["i_dark"]) == list(2 * x) and list(curves["i_light - i_dark"]) == list(x)
