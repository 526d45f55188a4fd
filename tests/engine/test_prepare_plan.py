"""The measure stage prepares a plan (a touch-off height map) only on poses it may touch."""

from __future__ import annotations

from labflow import hookimpl
from labflow.store import Store
from labflow_demo.effector import DemoProbe

PREPARED: list[list] = []


class PreparingProbe(DemoProbe):
    async def prepare_plan(self, poses):
        PREPARED.append(list(poses))


class Plugin:
    @hookimpl
    def labflow_register_end_effectors(self):
        return {"preparing-probe": PreparingProbe}


def test_prepare_plan_gets_only_the_poses_the_contact_check_accepts(small_demo, run_recipe):
    # k = 4 segments 1 mm long on each film; 3 mm apart, two of them on one film cannot both
    # be accepted, so some targets are refused: those must never reach prepare_plan.
    text = small_demo(rows=1, cols=2).replace("plugin: demo-probe", "plugin: preparing-probe")
    text = text.replace("params: {samples: 3}", "params: {samples: 3, min_separation_mm: 3}")
    PREPARED.clear()
    _, engine = run_recipe(text, extra=[Plugin()])
    store = Store(engine.run_dir)
    rows = list(store.measurements())
    store.close()
    touched = {(r["x_mm"], r["y_mm"], r["yaw_deg"]) for r in rows if r["status"] != "skipped"}
    skipped = [r for r in rows if r["status"] == "skipped"]
    assert skipped and touched  # the premise: some refused, some measured
    assert len(PREPARED) == 1
    prepared = {(round(p.x, 6), round(p.y, 6), round(p.theta_deg, 6)) for p in PREPARED[0]}
    assert prepared == {tuple(round(v, 6) for v in t) for t in touched}
