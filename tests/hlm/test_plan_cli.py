"""`vcrl plan` end to end in a subprocess: missions, the abstract JSON, outcomes, bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
DESIGN_KEYS = {"feasible", "meta_policy", "path", "required", "predicted_reach", "objective", "next_to_train", "guarantee"}
LEFT = ["c0", "c1", "c2", "c3", "c4", "c5"]
RIGHT = ["c0", "c6", "c7", "c8", "c9", "c5"]


def vcrl(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["vcrl", "plan", *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=120)


def plan_json(*args: str | Path) -> tuple[int, dict[str, Any]]:
    out = vcrl(*args, "--json")
    assert out.returncode in (0, 1), out.stderr
    return out.returncode, json.loads(out.stdout)


def outcomes(tmp_path: Path, counts: dict[str, int], name: str = "lowfi.json") -> Path:
    path = tmp_path / name
    data = {"source": "low-fidelity", "subtasks": {c: {"successes": k, "trials": 100} for c, k in counts.items()}}
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


TABLE_I = {"c0": 100, "c1": 98, "c2": 100, "c3": 100, "c4": 90, "c5": 97, "c6": 62, "c7": 60, "c8": 58, "c9": 61}


def test_table_for_the_shipped_mission() -> None:
    out = vcrl("missions/warthog.yaml")
    assert out.returncode == 0, out.stderr
    assert "feasible: yes, certified optimal" in out.stdout
    assert "path: start -[c0]-> west" in out.stdout
    for c in TABLE_I:
        assert f"\n{c} " in out.stdout


def test_json_is_design_section_5(tmp_path: Path) -> None:
    code, plan = plan_json("missions/warthog.yaml", "--outcomes", outcomes(tmp_path, TABLE_I))
    assert code == 0
    assert set(plan) == DESIGN_KEYS
    assert set(plan["guarantee"]) == {"confidence", "lower_bound"}
    assert plan["feasible"] is True and plan["path"] == LEFT
    assert plan["next_to_train"] == "c4"
    assert plan["meta_policy"]["start"] == "c0" and plan["meta_policy"]["west"] == "c1"
    assert set(plan["required"]) == set(LEFT)
    assert plan["predicted_reach"] >= 0.95 - 1e-9
    assert 0.0 < plan["guarantee"]["lower_bound"] < 0.98 * 0.9 * 0.97


def test_barricade_re_plan_with_c2_exhausted(tmp_path: Path) -> None:
    barricaded = outcomes(tmp_path, {**TABLE_I, "c2": 0})
    code, plan = plan_json("missions/warthog-barricade.yaml", "--outcomes", barricaded)
    assert code == 0 and plan["path"] == LEFT and plan["next_to_train"] == "c2"
    code, plan = plan_json("missions/warthog-barricade.yaml", "--outcomes", barricaded, "--exhausted", "c2")
    assert code == 0 and plan["path"] == RIGHT and plan["next_to_train"] == "c8"
    assert plan["meta_policy"]["west"] == "c6"


def test_outcome_files_pool_in_order(tmp_path: Path) -> None:
    first = outcomes(tmp_path, {"c4": 90}, "a.json")
    second = outcomes(tmp_path, {"c4": 100}, "b.json")
    out = vcrl("missions/warthog.yaml", "--outcomes", first, second)
    assert out.returncode == 0, out.stderr
    row = next(line for line in out.stdout.splitlines() if line.startswith("c4 "))
    assert row.split()[1:3] == ["0.9500", "200"]


def test_abstract_json_and_confidence(tmp_path: Path) -> None:
    path = tmp_path / "hlm.json"
    tree = {
        "threshold": 0.9,
        "initial": "s0",
        "goal": "g",
        "subtasks": [
            {"id": "a", "from": "s0", "to": "s1", "successes": 95, "trials": 100},
            {"id": "b", "from": "s1", "to": "g", "successes": 90, "trials": 100},
            {"id": "c", "from": "s0", "to": "g", "p_hat": 0.5},
        ],
    }
    path.write_text(json.dumps(tree), encoding="utf-8")
    code, strict = plan_json(path)
    assert code == 0 and strict["path"] == ["a", "b"]
    assert strict["required"]["a"] * strict["required"]["b"] == pytest.approx(0.9)
    _, loose = plan_json(path, "--confidence", "0.5")
    assert loose["guarantee"]["confidence"] == 0.5
    assert loose["guarantee"]["lower_bound"] > strict["guarantee"]["lower_bound"]


def test_proven_infeasible_exits_1(tmp_path: Path) -> None:
    blocked = outcomes(tmp_path, {**TABLE_I, "c2": 0, "c8": 50})
    code, plan = plan_json("missions/warthog.yaml", "--outcomes", blocked, "--exhausted", "c2", "c8")
    assert code == 1
    assert plan["feasible"] is False and plan["objective"] is None and plan["required"] == {}
    assert plan["predicted_reach"] == pytest.approx(0.5)
    out = vcrl("missions/warthog.yaml", "--outcomes", blocked, "--exhausted", "c2", "c8")
    assert "feasible: NO, proven" in out.stdout and "0.5" in out.stdout


def bad_hlm(tmp_path: Path, tree: object) -> Path:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(tree), encoding="utf-8")
    return path


GOOD = {"threshold": 0.9, "initial": "s", "goal": "g", "subtasks": [{"id": "c", "from": "s", "to": "g", "p_hat": 0.5}]}


@pytest.mark.parametrize(
    ("make_args", "message"),
    [
        (lambda t: ["missions/warthog.yaml", "--outcomes", outcomes(t, {"c42": 5})], "unknown subtask id(s) c42"),
        (lambda t: ["missions/warthog.yaml", "--exhausted", "c42"], "--exhausted: unknown subtask 'c42'"),
        (
            lambda t: [bad_hlm(t, {**GOOD, "subtasks": [{"id": "c", "from": "s", "to": "g", "p_hat": 1.5}]})],
            "subtasks[0].p_hat: expected a probability in [0, 1], got 1.5",
        ),
        (lambda t: [bad_hlm(t, {k: v for k, v in GOOD.items() if k != "goal"})], "goal: expected a value"),
        (
            lambda t: [
                bad_hlm(
                    t,
                    {**GOOD, "subtasks": [{"id": "x", "from": "s", "to": "t"}, {"id": "y", "from": "t", "to": "s"}]},
                )
            ],
            "missing goal",
        ),
        (lambda t: [bad_hlm(t, {**GOOD, "goal": "h", "subtasks": [
            {"id": "x", "from": "s", "to": "t"}, {"id": "y", "from": "t", "to": "s"}, {"id": "z", "from": "u", "to": "h"}]})],
         "no sequence of subtasks leads from the initial state 's' to the goal 'h'"),
        (lambda t: ["missions/warthog.yaml", "--confidence", "1.5"], "--confidence: expected a number in (0, 1)"),
        (lambda t: ["pyproject.toml"], "expected a mission .yaml/.yml or an HLM .json file"),
        (lambda t: ["missions/none.yaml"], "cannot read the mission file"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, make_args: Any, message: str) -> None:
    out = vcrl(*make_args(tmp_path))
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert message in lines[0]


BLOCKER = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('torch', 'stable_baselines3', 'gymnasium', 'pybullet', 'rosbags', 'matplotlib'):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, Block())
from vcrl.core.cli import main
sys.exit(main(['plan', 'missions/warthog.yaml', '--json']))
"""


def test_plan_needs_only_the_plan_extra() -> None:
    out = subprocess.run([sys.executable, "-c", BLOCKER], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["feasible"] is True


def test_time_limit_reports_the_gap_of_an_unfinished_search(tmp_path: Path) -> None:
    # A knapsack-like chain of 160 stages: far more than a millisecond of branching.
    subtasks = []
    for i in range(160):
        a, b = f"s{i}", f"s{i + 1}" if i < 159 else "g"
        subtasks += [
            {"id": f"a{i}", "from": a, "to": b, "p_hat": 0.97 + 0.03 * ((i * 37) % 11) / 10, "exhausted": True},
            {"id": f"b{i}", "from": a, "to": b, "p_hat": 0.6 + 0.4 * ((i * 13) % 7) / 6},
            {"id": f"c{i}", "from": a, "to": b, "p_hat": 0.9 + 0.1 * ((i * 29) % 5) / 4, "exhausted": i % 2 == 0},
        ]
    path = bad_hlm(tmp_path, {"threshold": 0.9, "initial": "s0", "goal": "g", "subtasks": subtasks})
    out = vcrl(path, "--time-limit", "0.001", "--json")
    assert out.returncode == 0, out.stderr
    assert "warning: optimality not proven within 0.001 s: gap" in out.stderr
    assert json.loads(out.stdout)["feasible"] is True
    out = vcrl(path, "--time-limit", "0")
    assert out.returncode == 2 and "--time-limit: expected a number of seconds > 0" in out.stderr


def test_plan_from_a_run_uses_its_estimates_and_the_outcomes(tmp_path: Path) -> None:
    """`vcrl plan --run RUNDIR --outcomes F`: the run's low-fidelity counts pooled with SIL outcomes."""
    code, plan = plan_json("--run", "bundles/warthog-run")
    assert code == 0 and plan["path"] == LEFT
    shipped = json.loads((ROOT / "bundles/warthog-run/final.json").read_text(encoding="utf-8"))
    assert plan["required"] == pytest.approx(shipped["plan"]["required"])
    sil = tmp_path / "sil.json"
    sil.write_text(json.dumps({"source": "sil", "subtasks": {"c2": {"successes": 0, "trials": 20}}}), encoding="utf-8")
    code, pooled = plan_json("--run", "bundles/warthog-run", "--outcomes", sil)
    # c2 is now 100/120 = 0.83 pooled; the others keep their run estimates, so the plan asks c2
    # for what the task's 0.95 leaves after them and names it next to train.
    assert code == 0 and pooled["path"] == LEFT
    others = math.prod(p for name, p in plan["required"].items() if name != "c2")
    assert pooled["required"]["c2"] == pytest.approx(0.95 / others) and pooled["next_to_train"] == "c2"


def test_plan_needs_exactly_one_source(tmp_path: Path) -> None:
    both = vcrl("missions/warthog.yaml", "--run", "bundles/warthog-run")
    assert both.returncode == 2 and "exactly one" in both.stderr
    neither = vcrl()
    assert neither.returncode == 2 and "exactly one" in neither.stderr
    not_a_run = vcrl("--run", tmp_path)
    assert not_a_run.returncode == 2 and f"{tmp_path}: not a vcrl train run directory" in not_a_run.stderr


def _raw(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


@pytest.mark.parametrize(
    ("name", "data", "message"),
    [
        ("latin1.json", b'{"threshold": 0.9, "initial": "s\xe9"}', "not UTF-8 text: byte 0xe9 at line 1, column 33"),
        ("deep.json", b"[" * 100_000 + b"]" * 100_000, "nested deeper than 64 levels"),
        ("deep2.json", b'{"a":' * 80 + b"1" + b"}" * 80, "nested deeper than 64 levels"),
        ("syntax.json", b'{"threshold": 0.9,\n  "initial": }', "not valid JSON at line 2, column 14"),
        ("huge.json", json.dumps({**GOOD, "subtasks": [{**GOOD["subtasks"][0], "trials": 10**400, "successes": 1}]})
         .encode(), "trials: expected an integer >= 0 and <= 9007199254740992, got <integer of about 400 digits>"),
        ("bigp.json", json.dumps({**GOOD, "threshold": 10**400}).encode(), "threshold: expected a probability"),
        ("longint.json", b'{"threshold": ' + b"9" * 5000 + b"}", "not valid JSON"),
    ],
)
def test_hostile_plan_json_is_one_line_and_exit_2(tmp_path: Path, name: str, data: bytes, message: str) -> None:
    path = _raw(tmp_path, name, data)
    out = vcrl(path)
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: "), lines
    assert message in lines[0]
    assert len(lines[0]) < 400


def test_hostile_outcome_json_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bomb = {"subtasks": {"c0": {"successes": 10**400, "trials": 10**400}}}
    path = _raw(tmp_path, "outcomes.json", json.dumps(bomb).encode())
    out = vcrl("missions/warthog.yaml", "--outcomes", path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{path}: subtasks.c0.successes: expected an integer >= 0" in lines[0]


ALIAS_BOMB = "\n".join(
    ["a0: &a0 [1, 2, 3, 4, 5, 6, 7, 8, 9]"]
    + [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]" for i in range(1, 9)]
    + ["schema: *a8"]
)


def test_a_yaml_alias_bomb_is_refused_at_once(tmp_path: Path) -> None:
    path = _raw(tmp_path, "bomb.yaml", ALIAS_BOMB.encode())
    out = vcrl(path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and len(lines[0]) < 300, lines
    assert f"error: {path}: not valid YAML at line 2, column 10: alias *a0" in lines[0]
