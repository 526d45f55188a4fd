"""The campaign queue on a real PostgreSQL server: claims, leases, status, and the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from labflow.storage import StoreError
from labflow.testing.postgres import PASSWORD

pytest.importorskip("psycopg")

from labflow.campaigns import Queue  # noqa: E402  (needs psycopg)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def url(postgresql) -> str:
    return postgresql.new_database()


def test_stations_claiming_at_once_never_share_a_slide(url):
    submitter = Queue(url)
    cid = submitter.submit("demo", "h", "text", slides=6)
    submitter.close()
    got: list[int | None] = []
    start = threading.Barrier(8)

    def station(n: int) -> None:
        queue = Queue(url)
        start.wait()
        got.append(queue.claim(cid, f"s{n}", lease_s=60))
        queue.close()

    threads = [threading.Thread(target=station, args=(n,)) for n in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    claimed = sorted(s for s in got if s is not None)
    assert claimed == [1, 2, 3, 4, 5, 6] and got.count(None) == 2


def test_a_slide_whose_lease_ran_out_is_claimed_again_and_its_old_holder_told(url):
    queue = Queue(url)
    cid = queue.submit("demo", "h", "text", slides=1)
    assert queue.claim(cid, "killed", lease_s=0.3) == 1
    assert queue.claim(cid, "other", lease_s=60) is None  # leased: not free yet
    time.sleep(0.5)
    assert queue.claim(cid, "other", lease_s=60) == 1  # the lease ran out
    assert not queue.renew(cid, 1, "killed", lease_s=60)
    assert not queue.finish(cid, 1, "killed")
    assert queue.renew(cid, 1, "other", lease_s=60)
    assert queue.finish(cid, 1, "other")
    assert queue.claim(cid, "other", lease_s=60) is None  # done is never claimed again
    status = queue.status(cid)
    assert status["slides"] == {"pending": 0, "claimed": 0, "done": 1}
    assert status["stations"]["other"]["slides_done"] == 1
    assert status["stations"]["killed"]["slides_done"] == 0
    queue.close()


def test_status_counts_the_campaigns_measurements_from_the_store(url, tmp_path):
    from labflow.campaigns import run_name
    from labflow.geometry import Pose
    from labflow.protocols import Measurement
    from labflow.store import Store

    queue = Queue(url)
    cid = queue.submit("demo", "h", "text", slides=2)
    assert queue.status(cid)["measurements"] == 0
    store = Store(tmp_path / run_name(cid), url=url)
    for slide in ("1", "2"):
        store.record(slide, Measurement("A1", 0, Pose(0.0, 0.0, 0.0), "measured", True))
    with pytest.raises(Exception, match="(?i)unique"):  # (campaign, slide, film, pose) once
        store.record("1", Measurement("A1", 0, Pose(0.0, 0.0, 0.0), "measured", True))
    store.close()
    assert queue.status(cid)["measurements"] == 2
    with pytest.raises(StoreError, match="campaign 999 does not exist"):
        queue.status(999)
    queue.close()


def labflow(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labflow", *args], capture_output=True,
                          text=True, timeout=120, env=dict(os.environ))


def test_the_cli_submits_a_campaign_and_prints_its_status(url):
    recipe = str(ROOT / "recipes" / "demo.yaml")
    done = labflow("campaign", "submit", recipe, "--db", url, "--slides", "3")
    assert done.returncode == 0, done.stderr
    cid = int(done.stdout.strip())
    status = labflow("campaign", "status", str(cid), "--db", url)
    assert status.returncode == 0, status.stderr
    got = json.loads(status.stdout)
    assert got["campaign"] == cid and got["name"] == "demo"
    assert got["slides"] == {"pending": 3, "claimed": 0, "done": 0}
    missing = labflow("campaign", "status", str(cid + 1), "--db", url)
    err = missing.stderr.strip()
    assert missing.returncode == 1 and len(err.splitlines()) == 1, err
    assert f"campaign {cid + 1} does not exist" in err and PASSWORD not in err, err


def test_the_lab_commands_say_in_one_line_what_is_wrong_and_never_the_password(
        url, postgresql, tmp_path):
    recipe = str(ROOT / "recipes" / "photoconductivity-campaign.yaml")
    cid = int(labflow("campaign", "submit", recipe, "--db", url).stdout)
    wrong = postgresql.url(password="not-the-Secret-42")
    away = f"postgresql://labflow:hunter2-xyz@/postgres?host={tmp_path}"  # no server there
    cases = [
        (("station", recipe, "--db", wrong), "password authentication failed"),
        (("campaign", "submit", recipe, "--db", wrong), "password authentication failed"),
        (("campaign", "status", "--db", away), "No such file"),
        (("export", "--db", away, "--campaign", str(cid), "--out", str(tmp_path / "x.csv")),
         "No such file"),
        (("station", recipe, "--db", url, "--campaign", str(cid + 1)),
         f"campaign {cid + 1} does not exist"),
    ]
    for args, why in cases:
        done = labflow(*args)
        err = done.stderr.strip()
        assert done.returncode == 1 and len(err.splitlines()) == 1, (args[0], err)
        assert why in err, err
        for secret in (PASSWORD, "not-the-Secret-42", "hunter2-xyz"):
            assert secret not in err + done.stdout, err
