"""The fault battery's CPU cases (scripts/fault_battery.py; docs/faults.md), each in real fast_td3.py runs at CPU sizes:
every check of each case must hold. kill9 kills 4 times here (the battery's default is 20)."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import fault_battery  # noqa: E402


def explained(outcome: dict) -> str:
    lines = [f"{outcome['case']}: {outcome['what_happened']}"]
    lines += [f"  [{'ok' if check['ok'] else 'FAILED'}] {check['check']}" for check in outcome["checks"]]
    return "\n".join(lines)


@pytest.mark.parametrize("case", fault_battery.CPU_CASES)
def test_case_passes(case, tmp_path):
    outcome = fault_battery.run_case(case, tmp_path / case, kills=4, seed=0)
    assert outcome["case"] == case and outcome["checks"], explained(outcome)
    assert outcome["passed"] is True, explained(outcome)


def test_the_cli_prints_one_table_and_exits_1_where_a_case_failed(tmp_path, monkeypatch, capsys):
    fake = {"good": lambda work, **_: fault_battery.result("good", fault_battery.Checks([{"check": "a", "ok": True}]),
                                                            "fine"),
            "bad": lambda work, **_: fault_battery.result("bad", fault_battery.Checks([{"check": "b", "ok": False}]),
                                                           "broke"),
            "away": lambda work, **_: {"case": "away", "passed": None, "what_happened": "not run: needs a CUDA device",
                                       "checks": []},
            "crash": lambda work, **_: 1 / 0}
    monkeypatch.setattr(fault_battery, "CASES", fake)
    assert fault_battery.main(["--cases", "good,away", "--out", str(tmp_path / "w")]) == 0  # not run is no failure
    assert fault_battery.main(["--cases", "good,bad,away,crash", "--json", str(tmp_path / "r.json")]) == 1
    table = capsys.readouterr().out.split("case ")[-1]
    assert "good             passed" in table and "bad              FAILED" in table and "failed check: b" in table
    assert "away             not run" in table and "not run: needs a CUDA device" in table
    assert "ZeroDivisionError" in table  # a battery bug is a failed case, with its trace
    results = json.loads((tmp_path / "r.json").read_text())
    assert [r["passed"] for r in results] == [True, False, None, False]
    with pytest.raises(SystemExit):
        fault_battery.main(["--cases", "nope"])
