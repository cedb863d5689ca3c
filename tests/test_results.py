"""The results command (chdlite.results): paired statistics, the pairing check, the JSON file
and the command line, with cheap stand-in planners (no training)."""
from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest

from chdlite import records
from chdlite import results as R
from chdlite import results_command as RC
from chdlite import results_file      # where resumable looks up config_drift
from chdlite.hier_configs import HierConfig
from chdlite.planners.base import Plan

UMAZE = "chdlite/PymunkMaze-UMaze-v0"
EPISODES = 3


@pytest.fixture(autouse=True)
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("CHDLITE_BUDGET", raising=False)
    return tmp_path / "cache"


@dataclasses.dataclass(frozen=True)
class FakeConfig:
    name: str
    dim_mults: tuple = (1, 2)
    classifier: str = "none"


class Line:
    """Plans a straight line from the start to the goal (through walls: it gets stuck)."""

    def __init__(self, name="line", steps=120, options=None):
        self.steps, self.options = steps, dict(options or {})
        self.cfg = FakeConfig(name)
        self.train_seconds = 1.5

    def plan(self, obs, goal_xy, seed=0):
        xy = np.linspace(np.asarray(obs)[:2], goal_xy, self.steps)
        return Plan(np.c_[xy, np.gradient(xy, axis=0)], np.zeros((self.steps, 2)))

    def with_options(self, progress=False, **kw):
        return Line(self.cfg.name, self.steps, {**self.options, **kw})


class StandStill:
    def plan(self, obs, goal_xy, seed=0):
        s = np.r_[np.asarray(obs)[:2], 0.0, 0.0]
        return Plan(np.tile(s, (20, 1)), np.zeros((20, 2)))


def fake_planners(calls=None, fail_at=None):
    """load_planner(method, maze) with stand-ins; raises on call number ``fail_at``."""
    made = {"diffuser": StandStill, "bhd": lambda: Line("bhd", steps=200), "chd": lambda: Line("chd")}
    calls = [] if calls is None else calls

    def load(method, maze):
        calls.append((method, maze))
        if fail_at is not None and len(calls) == fail_at:
            raise RuntimeError("simulated crash while loading")
        return made[method]()

    return load


# ----------------------------------------------------------------------------- statistics
def test_paired_difference_is_per_episode():
    # the methods differ by +-1 per episode, but the episodes themselves vary a lot
    a = np.array([10.0, 100.0, 200.0, 50.0])
    b = np.array([9.0, 99.0, 201.0, 49.0])
    p = records.paired_difference(a, b)
    d = a - b
    assert p["n"] == 4 and p["mean"] == pytest.approx(d.mean())
    assert p["se"] == pytest.approx(d.std(ddof=1) / 2.0)
    u = records.unpaired_difference(a, b)
    assert u["mean"] == pytest.approx(p["mean"])
    assert u["se"] > 50 * p["se"]                       # the unpaired se is swamped by episode variance
    # reordering one side breaks the pairing and changes the se, not the mean
    q = records.paired_difference(a, b[::-1])
    assert q["mean"] == pytest.approx(p["mean"]) and q["se"] != pytest.approx(p["se"])
    assert records.paired_difference([1.0], [0.5]) == {"mean": 0.5, "se": None, "n": 1}
    with pytest.raises(ValueError, match="equal-length"):
        records.paired_difference([1.0, 2.0], [1.0])


def _fake_scores(starts, goals, seed=0, returns=None):
    n = len(starts)
    return SimpleNamespace(returns=np.zeros(n) if returns is None else np.asarray(returns, float),
                           success=np.zeros(n, bool), start_cells=np.array(starts), goal_cells=np.array(goals),
                           seed=seed, task="maze2d", env_id=UMAZE, normalized=lambda which: None)


def test_pairing_check_raises_on_mismatched_episodes():
    ok = _fake_scores([(3, 1), (2, 3)], [(1, 1), (1, 1)])
    R.check_pairing({"bhd": ok, "chd": _fake_scores([(3, 1), (2, 3)], [(1, 1), (1, 1)])})
    with pytest.raises(ValueError, match=r"episode 1 starts .*'chd'"):
        R.check_pairing({"bhd": ok, "chd": _fake_scores([(3, 1), (3, 3)], [(1, 1), (1, 1)])})
    with pytest.raises(ValueError, match="episode 0 goals"):
        R.check_pairing({"bhd": ok, "chd": _fake_scores([(3, 1), (2, 3)], [(1, 2), (1, 1)])})
    with pytest.raises(ValueError, match="3 episodes"):
        R.check_pairing({"bhd": ok, "chd": _fake_scores([(3, 1)] * 3, [(1, 1)] * 3)})
    with pytest.raises(ValueError, match="seed"):
        R.check_pairing({"bhd": ok, "chd": _fake_scores([(3, 1), (2, 3)], [(1, 1), (1, 1)], seed=1)})
    # paired_entries checks before it computes anything
    with pytest.raises(ValueError, match="not paired"):
        R.paired_entries("umaze", "maze2d", {"bhd": ok, "chd": _fake_scores([(1, 3), (2, 3)], [(1, 1)] * 2)})


def test_run_pairs_the_episodes_and_checks_the_pairing(tmp_path):
    from chdlite.evaluation import evaluate

    def shifted(planner, env_id, **kw):      # one method silently gets other episodes
        if isinstance(planner, StandStill):
            kw["seed"] += 1
        return evaluate(planner, env_id, **kw)

    with pytest.raises(ValueError, match="not paired"):
        R.run([("umaze", "maze2d")], fake_planners(), episodes=EPISODES, seed=0, reference=False,
              progress=False, evaluate_fn=shifted)


# ----------------------------------------------------------------------------- the run and the file
def test_run_writes_json_that_round_trips(tmp_path):
    out = tmp_path / "res" / "r.json"
    calls = []
    res = R.run([("umaze", "multi2d")], fake_planners(calls), episodes=EPISODES, seed=2, ablations=True,
                chd_options={"lambda_g": 0.5}, out=out, meta={"command": ["x"], "budget": "default"},
                progress=False)
    assert calls == [("diffuser", "umaze"), ("bhd", "umaze"), ("chd", "umaze")]
    assert res["complete"] is True and res["finished"] is not None
    names = [r["method"] for r in res["runs"]]
    assert names == ["diffuser", "bhd", "chd", *R.ABLATIONS]
    by = {r["method"]: r for r in res["runs"]}
    assert by["chd"]["options"] == {"lambda_g": 0.5}
    assert by["chd[schedule_mode=sync]"]["options"] == {"lambda_g": 0.5, "schedule_mode": "sync"}
    assert by["chd"]["config"] == {"name": "chd", "dim_mults": [1, 2], "classifier": "none"}  # tuple -> list
    assert by["bhd"]["train_seconds"] == 1.5 and by["diffuser"]["train_seconds"] is None
    for r in res["runs"]:
        assert len(r["returns"]) == EPISODES and r["start_cells"] == by["diffuser"]["start_cells"]
        assert r["goal_cells"] == by["diffuser"]["goal_cells"] and r["env_id"] == UMAZE
    # every paired entry is the per-episode difference of the stored returns / scores
    pairs = {(p["a"], p["b"], p["metric"]): p for p in res["paired"]}
    assert {(a, b) for a, b, _ in pairs} == {("chd", "bhd"), ("chd", "diffuser"),
                                             *(("chd", n) for n in R.ABLATIONS)}
    for (a, b, metric), p in pairs.items():
        key = {"return": "returns", "success": "success", "d4rl_score": "returns"}[metric]
        va, vb = np.array(by[a][key], float), np.array(by[b][key], float)
        if metric == "d4rl_score":
            from chdlite.evaluation import D4RL_REF
            lo, hi = D4RL_REF["umaze"]
            va, vb = 100 * (va - lo) / (hi - lo), 100 * (vb - lo) / (hi - lo)
        d = va - vb
        assert p["n"] == EPISODES and p["mean"] == pytest.approx(d.mean())
        assert p["se"] == pytest.approx(d.std(ddof=1) / np.sqrt(EPISODES))
    # the file is strict JSON and load() returns the same content
    text = out.read_text()
    assert "NaN" not in text and not list(out.parent.glob("*.tmp"))
    assert R.load(out) == json.loads(json.dumps(res))
    t = R.table(out)
    assert "umaze / multi2d" in t and "chd - bhd" in t and "chd - chd[lambda_g=0]" in t and "PARTIAL" not in t


def test_partial_results_are_written_and_marked_incomplete(tmp_path):
    out = tmp_path / "partial.json"
    with pytest.raises(RuntimeError, match="simulated crash"):
        # calls 1-3 load the first job's methods, call 4 is the second job's first
        R.run([("umaze", "maze2d"), ("umaze", "multi2d")], fake_planners(fail_at=4), episodes=2,
              reference=False, out=out, meta={"command": [], "budget": "default"}, progress=False)
    res = R.load(out)
    assert res["complete"] is False and res["finished"] is None
    assert "simulated crash" in res["error"]
    assert {(r["maze"], r["task"]) for r in res["runs"]} == {("umaze", "maze2d")}
    assert {p["task"] for p in res["paired"]} == {"maze2d"}
    assert "PARTIAL" in R.table(res)


def test_load_rejects_missing_corrupt_and_foreign_files(tmp_path):
    with pytest.raises(R.ResultsError, match="no results file"):
        R.load(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": 1, "runs": [')
    with pytest.raises(R.ResultsError, match="not a readable JSON"):
        R.load(bad)
    bad.write_text("[1, 2]")
    with pytest.raises(R.ResultsError, match="JSON list"):
        R.load(bad)
    good = {"schema": 1, "complete": True, "command": [], "budget": "default", "seed": 0, "episodes": 1,
            "runs": [], "paired": []}
    bad.write_text(json.dumps({**good, "schema": 2}))
    with pytest.raises(R.ResultsError, match="schema 2"):
        R.load(bad)
    bad.write_text(json.dumps({k: v for k, v in good.items() if k != "runs"}))
    with pytest.raises(R.ResultsError, match="runs"):
        R.load(bad)
    bad.write_text(json.dumps({**good, "runs": [{"maze": "umaze"}]}))
    with pytest.raises(R.ResultsError, match=r"runs\[0\] lacks"):
        R.load(bad)
    bad.write_text(json.dumps(good))
    assert R.load(bad)["runs"] == [] and "no finished runs" in R.table(R.load(bad))


def test_run_validates_its_arguments():
    load = fake_planners()
    with pytest.raises(ValueError, match="episodes"):
        R.run([("umaze", "maze2d")], load, episodes=0)
    with pytest.raises(ValueError, match="tiny"):
        R.run([("tiny", "maze2d")], load, episodes=1)
    with pytest.raises(ValueError, match="antmaze"):
        R.run([("umaze", "antmaze")], load, episodes=1)
    with pytest.raises(ValueError, match="jdm"):
        R.run([("umaze", "maze2d")], load, episodes=1, methods=["jdm"])
    with pytest.raises(ValueError, match="need 'chd'"):
        R.run([("umaze", "maze2d")], load, episodes=1, methods=["bhd"], ablations=True)
    with pytest.raises(ValueError, match="h_dim"):
        R.run([("umaze", "maze2d")], load, episodes=1, chd_options={"h_dim": 3})


# ----------------------------------------------------------------------------- the command line
def _error(capsys, argv):
    with pytest.raises(SystemExit) as e:
        RC.parse_args(argv)
    assert e.value.code == 2
    return capsys.readouterr().err


def test_cli_defaults_and_options(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    a = RC.parse_args([])
    assert (a.budget, a.mazes, a.tasks, a.methods) == ("default", list(R.MAZES), list(R.TASKS), list(R.METHODS))
    assert (a.episodes, a.seed, a.chd_options, a.ablations, a.no_reference) == (100, 0, {}, False, False)
    assert str(a.out) == "results/default.json" and (tmp_path / "results").is_dir()
    monkeypatch.setenv("CHDLITE_BUDGET", "full")
    assert RC.parse_args([]).budget == "full" and str(RC.parse_args([]).out) == "results/full.json"
    a = RC.parse_args(["--budget", "default", "--mazes", "umaze", "medium", "umaze", "--tasks", "maze2d",
                      "--episodes", "7", "--seed", "3", "--out", str(tmp_path / "o" / "x.json"),
                      "--chd-options", "lambda_g=0.5", "t_max=none", "trace=false", "n_guide_steps=2",
                      "classifier=trajectory", "--ablations"])
    assert a.mazes == ["umaze", "medium"] and a.episodes == 7 and a.seed == 3 and a.ablations
    assert a.chd_options == {"lambda_g": 0.5, "t_max": None, "trace": False, "n_guide_steps": 2,
                             "classifier": "trajectory"}
    assert (tmp_path / "o").is_dir()


def test_cli_rejects_bad_input(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert "tiny" in _error(capsys, ["--mazes", "tiny"])
    assert "antmaze" in _error(capsys, ["--tasks", "antmaze"])
    assert "jdm" in _error(capsys, ["--methods", "jdm"])
    assert ">= 1" in _error(capsys, ["--episodes", "0"])
    assert "--episodes" in _error(capsys, ["--episodes", "many"])
    assert "huge" in _error(capsys, ["--budget", "huge"])
    monkeypatch.setenv("CHDLITE_BUDGET", "huge")
    assert "CHDLITE_BUDGET" in _error(capsys, [])
    monkeypatch.delenv("CHDLITE_BUDGET")
    err = _error(capsys, ["--chd-options", "h=64"])
    assert "'h'" in err and "sampling field" in err and "lambda_g" in err
    assert "key=value" in _error(capsys, ["--chd-options", "lambda_g"])
    assert "lambda_g" in _error(capsys, ["--chd-options", "lambda_g=big"])
    assert "schedule_mode" in _error(capsys, ["--chd-options", "schedule_mode=sideways"])
    assert "need chd" in _error(capsys, ["--methods", "bhd", "diffuser", "--ablations"])
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    err = _error(capsys, ["--out", str(blocker / "sub" / "r.json")])
    assert "--out" in err and "cannot create" in err
    assert "is a directory" in _error(capsys, ["--out", str(tmp_path)])


def test_sampling_fields_are_the_configs():
    # the CLI validates --chd-options against the same tuple with_options accepts
    fields = {f.name for f in dataclasses.fields(HierConfig)}
    assert set(HierConfig.SAMPLING_FIELDS) <= fields
    for opts in R.ABLATIONS.values():
        assert set(opts) <= set(HierConfig.SAMPLING_FIELDS)


def test_main_writes_the_file_and_prints_the_table(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(R, "trained_planners", lambda budget, progress=True: fake_planners())
    out = tmp_path / "r" / "default.json"
    argv = ["--mazes", "umaze", "--tasks", "maze2d", "--episodes", "2", "--seed", "1", "--out", str(out),
            "--no-progress", "--no-reference"]
    assert RC.main(argv) == 0
    res = R.load(out)
    assert res["command"] == ["python", "-m", "chdlite.results", *argv]
    assert (res["budget"], res["seed"], res["episodes"], res["complete"]) == ("default", 1, 2, True)
    assert res["commit"] is None or len(res["commit"]) == 40
    assert res["dirty"] in (None, True, False) and res["torch_threads"] >= 1
    assert res["machine"]["python"] and res["wall_seconds"] >= 0
    # the CPU's model name where the OS gives one: same-platform hosts can train at different speeds
    assert "cpu_model" in res["machine"]
    assert res["machine"]["cpu_model"] is None or isinstance(res["machine"]["cpu_model"], str)
    assert [r["method"] for r in res["runs"]] == ["diffuser", "bhd", "chd"]
    printed = capsys.readouterr().out
    assert "umaze / maze2d" in printed and "chd - diffuser" in printed and str(out) in printed


def test_config_drift_names_the_fields_that_changed():
    from chdlite import configs

    cfg = records.jsonable(configs.get("diffuser-umaze", budget="default"))
    res = {"budget": "default", "runs": [{"maze": "umaze", "method": "diffuser", "config": dict(cfg)},
                                          {"maze": "umaze", "method": "chd[classifier=none]", "config": {}}]}
    assert R.config_drift(res) == []
    res["runs"][0]["config"]["train_steps"] = cfg["train_steps"] + 1
    assert R.config_drift(res) == [("umaze", "diffuser", "train_steps", cfg["train_steps"] + 1,
                                          cfg["train_steps"])]
    hier = records.jsonable(configs.get("chd-umaze", budget="default"))
    hier["lambda_g"] = 0.0                      # a sampling option is not a different model
    res = {"budget": "default", "runs": [{"maze": "umaze", "method": "chd", "config": hier}]}
    assert R.config_drift(res) == []
    # a field the file predates counts only where today's value is not that field's default
    old = {k: v for k, v in records.jsonable(configs.get("chd-umaze", budget="default")).items() if k != "segment_reward"}
    res = {"budget": "default", "runs": [{"maze": "umaze", "method": "chd", "config": old}]}
    assert R.config_drift(res) == []
    old.pop("ll_subgoal_input")                 # registered as "hl_x0", not the field's default "cond"
    assert R.config_drift(res) == [("umaze", "chd", "ll_subgoal_input", None, "hl_x0")]


def test_resume_keeps_finished_jobs_and_refuses_another_experiment(tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(R, "trained_planners", lambda budget, progress=True: fake_planners(calls))
    monkeypatch.setattr(results_file, "config_drift", lambda res: [])     # stand-ins have no registered config
    out = tmp_path / "r.json"
    base = ["--tasks", "maze2d", "--episodes", "2", "--out", str(out), "--no-progress", "--no-reference"]
    assert RC.main(["--mazes", "umaze", *base]) == 0
    first = R.load(out)
    calls.clear()
    assert RC.main(["--mazes", "umaze", "medium", *base, "--resume"]) == 0
    res = R.load(out)
    assert {m for _, m in calls} == {"medium"}                  # the U-maze was not run again
    assert res["resumed"]["jobs"] == [["umaze", "maze2d"]]
    kept = [r for r in res["runs"] if r["maze"] == "umaze"]
    assert [r["returns"] for r in kept] == [r["returns"] for r in first["runs"]]
    assert {(p["maze"]) for p in res["paired"]} == {"umaze", "medium"}
    with pytest.raises(R.ResultsError, match=r"other \['episodes'\]"):
        RC.main(["--mazes", "umaze", *base[:2], "--episodes", "3", *base[4:], "--resume"])
    monkeypatch.setattr(results_file, "config_drift", lambda res: [("umaze", "bhd", "h", 32, 16)])
    with pytest.raises(R.ResultsError, match="registered configs changed"):
        RC.main(["--mazes", "umaze", *base, "--resume"])


def _iso_summary(val_seed=100000, budget="default"):
    rows = {"bhd": {"setting": {}, "success": 0.5, "d4rl_mean": 50.0, "d4rl_se": 5.0, "n": 4, "coherence": {}}}
    return {"budget": budget, "commit": "abc", "seed": 0, "episodes": 4, "val_seed": val_seed, "val_episodes": 2,
            "mazes": [{"maze": "umaze", "rows": {"hl_x0": rows},
                       "effects": {"hl_x0": [{"effect": "total", "a": "chd", "b": "bhd", "mean": 1.0, "se": 0.5}]}}]}


def test_isolation_summaries_are_checked_and_printed():
    R.check_isolation([_iso_summary()], "default", seed=0, episodes=100)
    with pytest.raises(R.ResultsError, match="overlap"):
        R.check_isolation([_iso_summary(val_seed=50)], "default", seed=0, episodes=100)
    with pytest.raises(R.ResultsError, match="budget 'full'"):
        R.check_isolation([_iso_summary(budget="full")], "default", seed=0, episodes=100)
    res = R.run([("umaze", "maze2d")], fake_planners(), episodes=2, reference=False, progress=False,
                isolation=[_iso_summary()])
    text = R.table(res)
    assert "umaze, LL hl_x0: bhd 50% / 50.0" in text and "total +1.0 ± 0.5" in text


def test_isolation_summary_drops_the_per_episode_lists(tmp_path):
    from chdlite import isolation
    r = {"setting": {}, "d4rl": [1.0, 3.0], "success": [True, False], "start_cells": [[1, 1], [1, 2]],
         "coherence": [{}, {}], "coherence_summary": {"crosses_wall": {"rate": 0.5}}}
    res = {"complete": True, "budget": "default", "seed": 0, "episodes": 2, "val_seed": 100000, "val_episodes": 1,
           "mazes": [{"maze": "umaze", "rows": {"hl_x0": {"bhd": r}}, "selection": {"bhd": {"chosen": {}}},
                      "effects": {"hl_x0": []}, "repair": {"hl_x0": {"cases": [3], "repaired": [], "repair_rate": 0.0}}}]}
    s = isolation.summary(res)
    row = s["mazes"][0]["rows"]["hl_x0"]["bhd"]
    assert row["d4rl_mean"] == 2.0 and row["d4rl_se"] == pytest.approx(1.0) and row["success"] == 0.5
    assert "coherence" in row and "start_cells" not in row
    assert s["mazes"][0]["repair"]["hl_x0"] == {"cases": 1, "repaired": 0, "repair_rate": 0.0}
    with pytest.raises(ValueError, match="not complete"):
        isolation.summary(dict(res, complete=False))


def test_join_makes_one_file_from_runs_over_disjoint_jobs(tmp_path):
    kw = dict(episodes=2, seed=0, methods=("diffuser", "bhd"), reference=False, progress=False)
    a, b, c = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "c.json"
    meta = lambda commit: {"commit": commit, "command": ["test"], "budget": "default"}
    R.run([("umaze", "maze2d")], fake_planners(), out=a, meta=meta("abc"), **kw)
    R.run([("umaze", "multi2d")], fake_planners(), out=b, meta=meta("def"), **kw)
    joined = R.join([a, b])
    assert sorted({(r["maze"], r["task"]) for r in joined["runs"]}) == [("umaze", "maze2d"), ("umaze", "multi2d")]
    assert joined["jobs"] == [["umaze", "maze2d"], ["umaze", "multi2d"]] and joined["commits"] == ["abc", "def"]
    assert {r["commit"] for r in joined["runs"] if r["task"] == "multi2d"} == {"def"}
    assert len(joined["paired"]) == 2 * len(R.run([("umaze", "maze2d")], fake_planners(), **kw)["paired"])
    with pytest.raises(R.ResultsError, match="is in both"):
        R.join([a, a])
    R.run([("umaze", "multi2d")], fake_planners(), out=c, meta=meta("ghi"), **dict(kw, seed=1))
    with pytest.raises(R.ResultsError, match="differ in 'seed'"):
        R.join([a, c])
