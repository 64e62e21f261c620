"""The reference-rig benchmark's plan and scoring on hand-made diagnoses and labels.

No diagnosis runs here: the rows are written by hand and every expected figure is counted
by hand in the comments.
"""

from __future__ import annotations

import math

import bench_reference_diagnosis as B
import numpy as np
import pytest

from bench.bench_diagnosis import COMPARED


def _label(name=None, magnitude=None, **params):
    effects = [] if name is None else [{"name": name, "magnitude": magnitude,
                                        "parameters": params}]
    return {"effects": effects, "recordings": {"step": {"duration": 1.5}}}


def _effect(name, **params):
    return {"name": name, "where": "x",
            "parameters": {k: {"value": v, "ci95": None} for k, v in params.items()}}


def _contract(verdict, effects=(), before=None, after=None, rb=None, ra=None):
    return {"verdict": verdict, "effects": list(effects),
            "fit": {"before": before or {}, "after": after or {},
                    "relations": {"before": rb or {}, "after": ra or {}}}}


def _row(case, labels, contract, error=None):
    return {"case": case, "labels": labels, "contract": contract, "error": error,
            "t_diagnose": 10.0, "t_read": 1.0, "cpu_diagnose": 9.0, "peak_mb": 300.0,
            "recordings": ["step"], "recorded_s": 1.5, "gate": {}, "below_gate": []}


ROWS = [
    # A: null, consistent
    _row("A", _label(), _contract("consistent")),
    # B: null with a false gear backlash and an unexplained residual
    _row("B", _label(), _contract("mismatch", [_effect("gear_backlash", width_m=1e-5),
                                               {"name": "unexplained", "parameters": {}}])),
    # C: Coulomb 100 N found at 110 N (10 %), break-away 160 for 130 (23 %); current -50 %
    _row("C", _label("coulomb_friction", 100.0, coulomb_N=100.0, static_N=130.0),
         _contract("mismatch", [_effect("coulomb_friction", coulomb_N=110.0, static_N=160.0)],
                   {"motor_current": 0.1}, {"motor_current": 0.05},
                   {"actuator_mechanics": 0.2}, {"actuator_mechanics": 0.1})),
    # D: Coulomb 30 N missed
    _row("D", _label("coulomb_friction", 30.0, coulomb_N=30.0, static_N=40.0),
         _contract("consistent")),
    # E: saturation, 15 V found at 15.6 V (4 %); the touched voltage only -5 %, an untouched
    #    signal -50 %
    _row("E", _label("saturation", 0.5, voltage_limit_V=15.0),
         _contract("mismatch", [_effect("saturation", voltage_limit_V=15.6)],
                   {"motor_voltage": 0.1, "pendulum_position": 0.1},
                   {"motor_voltage": 0.095, "pendulum_position": 0.05})),
    # F: force offset, the diagnosis crashed
    _row("F", _label("force_offset", 50.0, offset_N=50.0), None, error="ValueError: x"),
    # G: Coulomb 500 N found at 520 (4 %), break-away 700 for 650 (7.7 %); position -20 %
    _row("G", _label("coulomb_friction", 500.0, coulomb_N=500.0, static_N=650.0),
         _contract("mismatch", [_effect("coulomb_friction", coulomb_N=520.0, static_N=700.0)],
                   {"actuator_position": 0.1, "load_force": 0.1},
                   {"actuator_position": 0.08, "load_force": 0.1})),
]


def test_scores_count_by_hand():
    res = B.reference_score([dict(r) for r in ROWS])
    o = res["overall"]
    # tp: C, E, G; fp: B's gear; fn: D, F
    assert (o["tp"], o["fp"], o["fn"]) == (3, 1, 2)
    assert o["precision"] == pytest.approx(3 / 4) and o["recall"] == pytest.approx(3 / 5)
    assert o["unexplained_reports"] == 1
    n = res["null"]
    assert (n["cases"], n["false_effects"], n["consistent"], n["unexplained"]) == (2, 1, 1, 1)
    # Coulomb: missed at 30, found at 100 and 500: floor ~ sqrt(30 * 100); 3x = 164 N
    fl = res["floors"]["coulomb_friction"]
    assert fl["bound"] == "~" and fl["floor"] == pytest.approx(math.sqrt(3000.0))
    assert res["floors"]["saturation"] == {"floor": 0.5, "bound": "<=", "tested": 1}
    assert res["floors"]["force_offset"]["floor"] is None
    a = res["at_3x_floor"]          # only G is at >= 3x its floor
    assert (a["cases"], a["tp"], a["fp"], a["fn"]) == (1, 1, 0, 0)
    assert a["params_compared"] == 2 and a["params_within_20pct"] == 1.0
    errs = {(p["case"], p["param"]): p["rel_err"] for p in res["parameters"]}
    assert errs == pytest.approx({("C", "coulomb_N"): 0.1, ("C", "static_N"): 30 / 130,
                                  ("E", "voltage_limit_V"): 0.04, ("G", "coulomb_N"): 0.04,
                                  ("G", "static_N"): 50 / 650})
    touched = {t["case"]: t for t in res["nrmse_touched"]}
    assert touched["C"]["ok"] and touched["C"]["best_touched"] == pytest.approx(0.5)
    assert not touched["E"]["ok"] and touched["E"]["signal"] == "motor_voltage"
    assert touched["G"]["ok"] and touched["G"]["signal"] == "actuator_position"
    assert set(touched) == {"C", "E", "G"}          # matched single effects only
    # contract gate, cases with effects B (no fit: fails), C, E, G (pass)
    g = res["nrmse_gate"]
    assert g["cases_with_effects"] == 4 and g["contract_down_10pct_and_none_up_2pct"] == 0.75
    md = B.markdown(res, ROWS, {"seed": 1, "recordings": ["step"]})
    assert "| NRMSE -10 % on a touched signal (matched single effects) | 2 of 3 | all |" in md
    assert "1 false, 1 unexplained in 2; 1 of 2 consistent" in md
    assert "| errors (crashes) | 1 | 0 |" in md
    assert "| contract NRMSE -10 % & none +2 % (cases with effects) | 3 of 4 | |" in md
    assert "| parameters within 20 % (>= 3x floor) | 2 of 2 | all |" in md
    assert md.count("| case_") == 0 and md.count("\n| C | coulomb_friction=100 |") == 1


def test_every_effect_of_the_rig_is_compared_where_it_can_be():
    """Each rig effect's label parameters meet the contract's COMPARED names, or a note says
    why not; the touched signals and the experiments it shows in are given."""
    rng = np.random.default_rng(0)
    for name, eff in B.EFFECTS.items():
        _, _, params = eff.apply(0.5 * (eff.low + eff.high), rng)
        shared = set(COMPARED[name]) & set(params)
        assert shared, name
        assert set(COMPARED[name]) <= set(params) or name in B.NOT_COMPARED, name
        assert B.TOUCHES[name] and B.SHOWS_IN[name]
    # saturation: the rig's share cut is an amplifier voltage limit of 30 V (1 - share)
    _, _, sat = B.EFFECTS["saturation"].apply(0.25, rng)
    assert sat["voltage_limit_V"] == pytest.approx(0.75 * B.PEAK_VOLTAGE)


def test_plan_is_seeded_and_spans_each_range():
    cases = B.plan(3, 4, 2, ["gear_backlash", "unmodeled_mode"], False, ["shows"])
    assert [c["effect"] for c in cases] == [None, None] + ["gear_backlash"] * 4 + \
        ["unmodeled_mode"] * 4
    assert len({c["seed"] for c in cases}) == len(cases)
    assert cases == B.plan(3, 4, 2, ["gear_backlash", "unmodeled_mode"], False, ["shows"])
    gear = [c["magnitude"] for c in cases if c["effect"] == "gear_backlash"]
    lo, hi = B.EFFECTS["gear_backlash"].low, B.EFFECTS["gear_backlash"].high
    q = [math.log(m / lo) / math.log(hi / lo) for m in gear]
    assert all(k / 4 < qk < (k + 1) / 4 for k, qk in enumerate(q))     # one per quarter
    assert cases[0]["only"] == sorted(set(B.SHOWS_IN["gear_backlash"])
                                      | set(B.SHOWS_IN["unmodeled_mode"]))
    assert cases[-1]["only"] == list(B.SHOWS_IN["unmodeled_mode"])
    quick = B.plan(1, 9, 9, sorted(B.EFFECTS), True, [])
    assert len(quick) == 3 and all(c["only"] == list(B.QUICK_RECORDINGS) for c in quick)
    cmd = B.rig_command(dict(cases[2], keep=None), "/o", "/o_labels")
    assert cmd[cmd.index("--effect") + 1] == "gear_backlash"
    assert float(cmd[cmd.index("--magnitude") + 1]) == gear[0]
    assert "--null" in B.rig_command(cases[0], "/o", "/l") and "--labels" in cmd
