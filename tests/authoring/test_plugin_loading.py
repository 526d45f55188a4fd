"""An entry point that loads something registering nothing is named in one warning line."""

from __future__ import annotations

import logging

from labflow.plugins import Registry, make_manager


def _dist(site, name: str, value: str) -> None:
    info = site / f"{name}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[labflow]\n{name} = {value}\n")


def test_a_shadowed_package_and_a_hookless_module_are_each_named(tmp_path, monkeypatch, caplog):
    site = tmp_path / "site"
    _dist(site, "shadowed_probe", "shadowed_probe")
    _dist(site, "hookless_probe", "hookless_probe")
    (site / "hookless_probe.py").write_text("def helper():\n    return 1\n")
    (tmp_path / "shadowed_probe" / "src").mkdir(parents=True)  # a project folder, no package
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.syspath_prepend(str(tmp_path))  # what the current directory is under pytest
    monkeypatch.setenv("LABFLOW_PLUGINS", "shadowed_probe,hookless_probe,labflow_marlin")
    with caplog.at_level(logging.WARNING, "labflow.plugins"):
        registry = Registry(make_manager())
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines
    hookless, shadowed = sorted(lines)
    assert hookless.startswith("labflow: plugin 'hookless_probe' (entry point hookless_probe = "
                               "'hookless_probe') loaded module 'hookless_probe', which ")
    assert "registers nothing" in hookless
    assert "as a namespace package" in shadowed and str(tmp_path / "shadowed_probe") in shadowed
    assert "src/ layout" in shadowed and "\n" not in shadowed
    assert registry.names("device") == ["marlin"]  # a plugin with hooks loads without a word
