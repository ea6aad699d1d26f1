"""``python -m dmca.evaluation.reproduce``: the one command behind docs/results (issue 3)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dmca.evaluation import reproduce as rp

ROOT = Path(__file__).resolve().parents[1]
HAVE_UNTRAINED = (ROOT / "models" / "untrained.json").is_file()


@pytest.mark.skipif(not HAVE_UNTRAINED, reason="models/untrained not present")
def test_quick_run_writes_every_grid_and_results_md(tmp_path: Path) -> None:
    out = tmp_path / "results"
    assert rp.main(["--out", str(out), "--quick", "--policies", "untrained,orca"]) == 0
    for plan in rp.PLANS:
        rows = json.loads((out / plan.name / "results.json").read_text())
        assert {r["policy"] for r in rows} == {"untrained", "orca"}
        assert {r["n_agents"] for r in rows} == set(plan.quick_agents)
        assert all(r["trials"] == 2 for r in rows)
        meta = json.loads((out / plan.name / "run.json").read_text())
        assert meta["quick"] and meta["command"].startswith("dmca eval --scenario " + plan.scenario)
        assert (out / plan.name / "results.md").is_file()
    assert (out / "circle_r0.5" / "plots" / "success_circle_r0.5.png").is_file()
    comm = out / "comm"
    links = json.loads((comm / "table4_links.json").read_text())
    assert [(r["model"], r["n_agents"]) for r in links] == [("untrained", 2), ("untrained", 4)]
    assert (comm / "fig8_link_hist_untrained.npz").is_file()
    assert (comm / "fig8_link_hist_untrained.png").is_file()
    md = (out / "RESULTS.md").read_text()
    for needle in ("# Results: DMCA reproduction (issue 3)", "Quick mode", "## 1. Issue 3 target",
                   "### circle_r0.5", "| orca | 4 |", "## 2. Against the paper", "| ORCA, paper |",
                   "| ORCA, ours |", "| DMCA, paper | 0.00 | 0.00 | 114.7 | 117.5 |", "### formation",
                   "## 4. Communication", "broadcast to all", "(345)", "fig8_link_hist_untrained.png",
                   "## 5. Provenance"):
        assert needle in md, needle
    summary = json.loads((out / "results_summary.json").read_text())
    assert summary["policies"] == ["untrained", "orca"]
    checks = summary["targets"]["circle_r0.5"]
    want = {(p, n) for p in ("untrained", "orca") for n in (4, 6)}
    assert {(c["policy"], c["n_agents"]) for c in checks} == want
    assert not any(c["pass"] for c in checks if c["policy"] == "untrained")  # untrained never arrives


def test_target_checks_criteria() -> None:
    t = rp.ISSUE3_TARGET["circle_r0.5"]
    row = {"policy": "p", "n_agents": 4, "success_rate": 1.0, "collision_rate": 0.0, "time_to_goal": 111.0}
    assert rp.target_checks([row], t)[0]["pass"]  # 111 <= 1.1 x 101
    slow = rp.target_checks([{**row, "time_to_goal": 111.2}], t)[0]
    assert not slow["pass"] and not slow["ok_ttg"] and slow["ok_sr"]
    assert not rp.target_checks([{**row, "time_to_goal": None}], t)[0]["pass"]
    assert not rp.target_checks([{**row, "collision_rate": 0.02}], t)[0]["ok_cr"]
    n30 = {**row, "n_agents": 30, "success_rate": 0.98, "collision_rate": 0.01, "time_to_goal": 340.0}
    assert rp.target_checks([n30], t)[0]["pass"]
    assert not rp.target_checks([{**n30, "success_rate": 0.975}], t)[0]["pass"]
    # The swap target has no steps: only SR and CR count; N outside the target is ignored.
    sw = rp.target_checks([{**row, "time_to_goal": None}, {**row, "n_agents": 8}], rp.ISSUE3_TARGET["swap"])
    assert len(sw) == 1 and sw[0]["pass"]


def test_paper_comparison_marks_shortfalls() -> None:
    rows = [
        {"policy": "dmca", "n_agents": 20, "success_rate": 0.9, "collision_rate": 0.05, "time_to_goal": None},
        {"policy": "dmca", "n_agents": 30, "success_rate": 1.0, "collision_rate": 0.0, "time_to_goal": 270.0},
    ]
    lines, short = rp.paper_comparison("circle_r0.5", rows)
    text = "\n".join(lines)
    assert "| DMCA, paper | 0.00 | 0.00 | 242.0 | 276.0 | 1.00 | 0.99 | 0.99 |" in text
    assert "| DMCA, ours | 0.05 | 0.00 | NR | 270.0 | **0.90** | 1.00 | 0.95 |" in text
    assert short == ["circle_r0.5, dmca, N = 20: SR 0.90 < paper 1.00"]


def test_default_policies_and_missing_models_are_skipped(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    assert rp.default_policies(["dmca", "dmca-lc", "ga3c"]) == [
        "dmca", "dmca-lc", "ga3c", "orca", "bvc", "ga3c-cadrl", "dmca+none", "dmca+broadcast", "dmca+distance:6"]
    import dmca.agent.onnx_policy as op

    monkeypatch.setattr(op, "MODELS_DIR", tmp_path)  # an empty models folder: no learned model loads
    choice = rp.choose_policies(["dmca", "dmca-lc"])
    assert [s.label for s in choice.specs] == ["orca", "bvc", "ga3c-cadrl"]  # the baselines need no card of ours
    skipped = dict(choice.skipped)
    assert set(skipped) == {"dmca", "dmca-lc", "dmca+none", "dmca+broadcast", "dmca+distance:6"}
    assert "dmca.json is missing" in skipped["dmca"] and "dmca-lc.json is missing" in skipped["dmca-lc"]
    assert choice.communicating == []


def test_bad_arguments_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert rp.main(["--out", str(tmp_path), "--grids", "nope"]) == 2
    assert "unknown grid 'nope'" in capsys.readouterr().err
    assert rp.main(["--out", str(tmp_path), "--trials", "0"]) == 2
    assert rp.main(["--out", str(tmp_path), "--policies", "nonsense-policy"]) == 2


@pytest.mark.skipif(not HAVE_UNTRAINED, reason="models/untrained not present")
def test_bare_model_name_dmca_reaches_models_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # From the repository root, "dmca" is also the package folder; the model must still come from models/.
    import shutil

    import dmca.agent.onnx_policy as op

    models = tmp_path / "models"
    models.mkdir()
    for f in ("untrained.json", "untrained.links.onnx", "untrained.policy.onnx"):
        shutil.copy(ROOT / "models" / f, models / f)
    (models / "untrained.json").rename(models / "dmca.json")
    monkeypatch.setattr(op, "MODELS_DIR", models)
    monkeypatch.chdir(ROOT)
    choice = rp.choose_policies(["dmca"], ["dmca", "dmca+none", "orca"])
    assert [s.label for s in choice.specs] == ["dmca", "dmca+none", "orca"]
    assert choice.specs[0].base == str(models / "dmca.json")
    assert [s.label for s in choice.communicating] == ["dmca"]


def test_merge_keeps_other_policies_rows(tmp_path):
    from dmca.evaluation.reproduce import main

    common = ["--out", str(tmp_path), "--quick", "--grids", "swap", "--no-comm", "--no-plots"]
    assert main([*common, "--policies", "orca"]) == 0
    assert main([*common, "--policies", "bvc", "--merge"]) == 0
    rows = json.loads((tmp_path / "swap" / "results.json").read_text())
    assert {r["policy"] for r in rows} == {"orca", "bvc"}
    assert main([*common, "--policies", "bvc"]) == 0  # without --merge the grid is replaced
    rows = json.loads((tmp_path / "swap" / "results.json").read_text())
    assert {r["policy"] for r in rows} == {"bvc"}
