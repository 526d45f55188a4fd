"""Session set-up shared by every test."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
THIRD_PARTY = ROOT / "tests" / "fixtures" / "thirdparty"

# A third-party plugin made visible through a real entry point: its .dist-info sits on
# sys.path, exactly as if it were pip-installed. Subprocesses get it through PYTHONPATH.
sys.path.insert(0, str(THIRD_PARTY))
os.environ["PYTHONPATH"] = os.pathsep.join(
    [str(THIRD_PARTY), *filter(None, [os.environ.get("PYTHONPATH")])]
)


@pytest.fixture(autouse=True)
def _fresh_registry(monkeypatch: pytest.MonkeyPatch):
    """Each test starts with a registry built from the environment it sets."""
    from labflow import plugins

    plugins.reset_registry()
    yield
    plugins.reset_registry()


def _small_slide_recipe(recipe: str, tmp: Path, replace: dict[str, str] | None = None) -> Path:
    """``recipes/<recipe>`` on a 2 x 4 slide (8 films) with its truth kept in ``tmp/truth``,
    plus any further ``{old: new}`` text replacements; written to ``tmp`` and returned."""
    text = (ROOT / "recipes" / recipe).read_text()
    lab = f'seed: 0, truth_maps: false, truth_dir: "{tmp / "truth"}", slide: {{rows: 2, cols: 4}},'
    edits = {
        "seed: 0, truth_maps: false,": lab,
        "seed: 0, truth_maps: false}": lab.rstrip(",") + "}",
        "grid: {rows: 5, cols: 7, pitch_mm: 10, origin_mm: [30, 25]}":
            "grid: {rows: 2, cols: 4, pitch_mm: 10, origin_mm: [45, 40]}",
        **(replace or {}),
    }
    for old, new in edits.items():
        text = text.replace(old, new, 1)
    assert text.count("rows: 2, cols: 4") == 2, f"{recipe}: the small-slide edit did not apply"
    path = tmp / f"small-{recipe}"
    path.write_text(text)
    return path


@pytest.fixture(scope="session")
def small_slide_recipe():
    """Make a recipe's 8-film variant: ``small_slide_recipe(name, tmp_dir, {old: new})``."""
    return _small_slide_recipe


def _run_labflow(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labflow", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def run_labflow():
    """Run the ``labflow`` command in a subprocess: ``run_labflow("run", recipe, ...)``."""
    return _run_labflow


class Started:
    """A ``labflow`` command started in a subprocess, its output going to temporary files (a
    pipe nobody reads while it runs could fill and stall it)."""

    def __init__(self, *args: str) -> None:
        self.args = [sys.executable, "-m", "labflow", *map(str, args)]
        # Open past this call (closed by stop()), hence no `with`.
        self._out = tempfile.TemporaryFile("w+")  # noqa: SIM115
        self._err = tempfile.TemporaryFile("w+")  # noqa: SIM115
        self.proc = subprocess.Popen(self.args, stdout=self._out, stderr=self._err, text=True)

    def finish(self, timeout: float = 300) -> subprocess.CompletedProcess:
        """Wait for it to end (``timeout`` s at most): its exit status and output."""
        returncode = self.proc.wait(timeout=timeout)
        self._out.seek(0)
        self._err.seek(0)
        return subprocess.CompletedProcess(self.args, returncode, self._out.read(),
                                           self._err.read())

    def stop(self) -> None:
        """Kill it if it still runs (a test that failed before it waited), close its files."""
        self.proc.kill()
        self.proc.wait()
        self._out.close()
        self._err.close()


@pytest.fixture(scope="session")
def start_labflow():
    """Start the ``labflow`` command in the background, so that independent runs go side by
    side: ``started = start_labflow("run", recipe, ...)``, later ``started.finish()`` (a
    ``CompletedProcess``, as ``run_labflow`` gives) and ``started.stop()``."""
    return Started


# pytest-xdist makes session fixtures once per worker, and `--dist loadfile` may send two files
# that share one to two workers: these folders' files go to one worker as a whole.
SHARED_SESSION_FIXTURES = (
    "tests/authoring/",  # authoring_plugins: a venv with every kind installed, then tested
)


# The longest files and folders (docs/benchmarks.md, "Test suite"), handed out first: xdist
# otherwise orders them by test count, and these few-test ones would end the run on one worker.
LONGEST_FIRST = (
    "tests/authoring/",
    "tests/store/test_station.py",
    "tests/engine/test_counts.py",
    "tests/campaign/test_registration.py",
    "tests/throughput/test_placement_bench.py",
    "tests/marlin/test_height.py",
    "tests/engine/test_durability.py",
    "tests/sim/test_slide.py",
)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config: pytest.Config, log):
    """``--dist loadfile``, with each folder above kept together on one worker and the
    longest work handed out first."""
    if config.getvalue("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class LoadFileSharing(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            path = super()._split_scope(nodeid)
            return next((d for d in SHARED_SESSION_FIXTURES if path.startswith(d)), path)

        def _assign_work_unit(self, node) -> None:
            for scope in reversed(LONGEST_FIRST):
                if scope in self.workqueue:
                    self.workqueue.move_to_end(scope, last=False)
            super()._assign_work_unit(node)

    return LoadFileSharing(config, log)
