"""chdlite.latency (the structure of its measurements, never a timing) and chdlite.paper."""
from pathlib import Path

import pytest
import torch

from chdlite import latency, paper, records

REPO = Path(__file__).resolve().parent.parent

TINY = dict(n_subgoals=3, h=8, hl_dim=8, hl_dim_mults=(1, 2), ll_dim=8, ll_dim_mults=(1, 2), cls_dim=8,
            cls_dim_mults=(1, 2), cls_hidden=16)


def test_measure_counts_the_rounds_of_each_schedule():
    torch.set_num_threads(1)
    T = 4
    res = latency.measure("umaze", T=T, plans=1, warmup=0, **TINY)
    rounds = {key: r for _, key, _, r, _ in res["rows"]}
    assert rounds["flat"] == T
    assert rounds["bhd"] == rounds["bhd0"] == rounds["chd_sync"] == 2 * T
    assert rounds["chd"] == rounds["chd0"] == rounds["chd_serial"] == T + 1
    assert all(s > 0 for s in res["seconds"].values())
    # the ideal-overlap floor lies between (T+1)/2T (equal costs) and (T+1)/T (one level free)
    assert (T + 1) / (2 * T) - 1e-9 <= res["floor"] <= (T + 1) / T
    # the floors are ratios of measured costs: only their form is checked, never a timing
    assert set(res["floors"]) == {"unguided", "guided", "unguided, contended", "guided, contended"}
    assert all(v > 0 for v in res["floors"].values()) and res["costs"]["HL + LL at once"] > 0
    # overheads: measured minus ideal, so measured = ideal + overhead for every planner
    for label, (a, b) in (("unguided", ("chd0", "bhd0")), ("guided", ("chd", "bhd"))):
        ideal = latency.ideal_seconds(res["configs"]["chd"], res["costs"], label == "guided")
        assert res["overheads"][label]["chd"] == pytest.approx(res["seconds"][a] - ideal["chd"])
        assert res["overheads"][label]["bhd"] == pytest.approx(res["seconds"][b] - ideal["bhd"])
    calls = {key: c for _, key, _, _, c in res["rows"]}
    assert calls["chd0"] == 0 and calls["bhd0"] == 0


def test_measure_rejects_no_plans():
    with pytest.raises(ValueError, match="plans"):
        latency.measure("umaze", T=2, plans=0, **TINY)


def test_balanced_width_is_one_of_the_tried_ones():
    _, _, cfg = latency.configs_for("umaze", 4, None, **TINY)
    dim, costs, ll = latency.balanced_hl_dim(cfg, dims=(8, 16))
    assert dim in costs and set(costs) <= {8, 16} and ll > 0


def test_paper_numbers_lookup():
    assert paper.maze_score("chd", "umaze") == (142.8, 2.9)
    assert paper.maze_score("bhd", "large", "multi2d") == (150.8, 6.0)
    with pytest.raises(KeyError, match="maze"):
        paper.maze_score("chd", "huge")
    with pytest.raises(KeyError, match="task"):
        paper.maze_score("chd", "umaze", "kitchen")
    with pytest.raises(KeyError, match="no 'jdm'"):
        paper.maze_score("jdm", "umaze")
    # Table 2's CHD column is the mean of Fig. 3's CHD row (the paper's own consistency)
    chd = [paper.MAZE_RESULTS["maze2d"][m]["chd"][0] for m in ("umaze", "medium", "large")]
    assert abs(sum(chd) / 3 - paper.ABLATIONS["maze2d"]["chd"][0]) < 0.1


def test_measure_can_time_a_subset_of_rows():
    res = latency.measure("umaze", T=2, plans=1, warmup=0, keys=["bhd", "chd", "chd0"], **TINY)
    assert set(res["seconds"]) == {"bhd", "chd", "chd0"}
    with pytest.raises(ValueError, match="include 'bhd' and 'chd'"):
        latency.measure("umaze", T=2, plans=1, keys=["chd"], **TINY)
    with pytest.raises(ValueError, match="keys must be among"):
        latency.measure("umaze", T=2, plans=1, keys=["bhd", "chd", "fast"], **TINY)


def test_ideal_seconds_follow_the_schedules():
    cfg = latency.configs_for("umaze", 4, None, **TINY)[2]
    import dataclasses
    cfg = dataclasses.replace(cfg, t_max=None, t_stopgrad=0, n_guide_steps=1, lambda_g=1.0, lambda_x=1.0)
    costs = {"HL call": 1.0, "LL call (CHD)": 3.0, "LL call (BHD)": 3.0, "segment classifier grad": 0.5,
             "HL classifier grad": 0.25}
    T = 4
    un = latency.ideal_seconds(cfg, costs, guided=False)
    assert un == {"bhd": T * (1.0 + 3.0), "chd": 1.0 + (T - 1) * 3.0 + 3.0}
    g = latency.ideal_seconds(cfg, costs, guided=True)
    # BHD: every HL step guided; CHD: the gradient sits behind the LL call in rounds 2..T and the last round
    assert g["bhd"] == T * (1.0 + 0.25) + T * 3.0
    assert g["chd"] == 1.0 + (T - 1) * (3.0 + 0.5) + (3.0 + 0.5)
    # an HL slower than LL + classifier hides the gradient completely
    slow_hl = dict(costs, **{"HL call": 5.0})
    assert latency.ideal_seconds(cfg, slow_hl, guided=True)["chd"] == 5.0 + (T - 1) * 5.0 + 3.5
    # contended: the two calls together cost what they were measured to cost, the gradient after them
    pair = dict(costs, **{"HL + LL at once": 3.5})
    c = latency.ideal_seconds(cfg, pair, guided=True, contended=True)
    assert c["bhd"] == g["bhd"] and c["chd"] == 1.0 + (T - 1) * (3.5 + 0.5) + (3.0 + 0.5)
    assert latency.ideal_seconds(cfg, pair, guided=False, contended=True)["chd"] == 1.0 + (T - 1) * 3.5 + 3.0
    with pytest.raises(KeyError):
        latency.ideal_seconds(cfg, costs, guided=False, contended=True)


def test_paired_floors_compare_each_turn_with_the_calls_timed_beside_it():
    cfg = latency.configs_for("umaze", 4, None, **TINY)[2]
    costs = {"HL call": 1e-3, "LL call (CHD)": 4e-3, "LL call (BHD)": 4e-3, "segment classifier grad": 2e-3,
             "HL classifier grad": 0.5e-3, "HL + LL at once": 4.5e-3}
    slow = {k: 2 * v for k, v in costs.items()}              # the machine twice as slow in turn 2
    turns = {"chd0": [0.8, 2.0], "bhd0": [1.0, 2.0], "chd": [0.9, 2.0], "bhd": [1.0, 1.6]}
    res = latency.paired_floors(cfg, turns, [costs, slow])
    assert set(res) == {"unguided", "guided", "unguided, contended", "guided, contended"}
    f = latency.floors(cfg, costs)
    # a floor is a ratio of costs: a machine that slows every call alike leaves it where it was
    assert latency.floors(cfg, slow) == pytest.approx(f)
    u = res["unguided"]
    assert u["measured"]["mean"] == pytest.approx(0.9) and u["measured"]["n"] == 2
    assert u["floor"]["mean"] == pytest.approx(f["unguided"]) and u["floor"]["se"] == pytest.approx(0.0, abs=1e-12)
    assert u["measured - floor"]["mean"] == pytest.approx(0.9 - f["unguided"])
    assert u["measured - floor"]["se"] == pytest.approx(0.1)       # turns 0.8 and 1.0: sd 0.141 / sqrt(2)
    assert u["measured"]["median"] == pytest.approx(0.9)
    # three turns, one stalled: the median keeps to the two others, the mean moves with it
    three = latency.paired_floors(cfg, {"chd0": [0.6, 0.6, 3.0], "bhd0": [1.0, 1.0, 1.0]}, [costs] * 3)
    d = three["unguided"]["measured - floor"]
    assert d["median"] == pytest.approx(0.6 - f["unguided"]) and d["mean"] == pytest.approx(1.4 - f["unguided"])
    g = res["guided"]["measured - floor"]
    assert g["mean"] == pytest.approx((0.9 + 1.25) / 2 - f["guided"])
    # only the rows that were timed are compared
    assert set(latency.paired_floors(cfg, {"chd": [1.0], "bhd": [1.0]}, [costs])) == {"guided", "guided, contended"}


def test_measure_pairs_every_turn_with_its_own_calls():
    res = latency.measure("umaze", T=2, plans=3, warmup=0, keys=["bhd", "bhd0", "chd", "chd0"], **TINY)
    for label in ("unguided", "guided", "unguided, contended", "guided, contended"):
        p = res["paired"][label]
        assert p["measured"]["n"] == p["floor"]["n"] == 3
        assert p["measured - floor"]["mean"] == pytest.approx(p["measured"]["mean"] - p["floor"]["mean"])
    # the raw turns are kept, and the paired comparison is what they give
    turns = res["turns"]
    assert len(turns["costs"]) == 3 and all(len(v) == 3 for v in turns["seconds"].values())
    again = latency.paired_floors(res["configs"]["chd"], turns["seconds"], turns["costs"])
    assert again["guided"]["measured - floor"]["mean"] == pytest.approx(res["paired"]["guided"]["measured - floor"]["mean"])


def test_the_device_is_checked_and_recorded():
    for bad in ("mps", "tpu", 3.5):
        with pytest.raises(ValueError, match="device must be"):
            latency.check_device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            latency.check_device("cuda")
        with pytest.raises(ValueError, match="no CUDA device"):
            latency.measure("umaze", T=2, plans=1, device="cuda", **TINY)
    res = latency.measure("umaze", T=2, plans=1, warmup=0, keys=["bhd", "chd"], device="cpu", **TINY)
    assert res["device"] == "cpu"


def test_the_benchmark_refuses_a_device_it_does_not_have(capsys):
    import importlib.util
    from pathlib import Path
    path = Path(__file__).parent.parent / "benchmarks" / "plan_latency.py"
    spec = importlib.util.spec_from_file_location("plan_latency", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    with pytest.raises(SystemExit):
        bench.main(["--device", "tpu"])
    assert "--device" in capsys.readouterr().err


def test_plan_latency_writes_every_number_it_prints_with_the_commit_and_machine(tmp_path):
    import importlib.util
    import json
    spec = importlib.util.spec_from_file_location("plan_latency", REPO / "benchmarks" / "plan_latency.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    res = latency.measure("umaze", T=2, plans=2, warmup=0, **TINY)
    data = bench.record(res, ["--T", "2"], started="2026-01-01T00:00:00+00:00", reference={"before": 1.5, "after": 2.5})
    path = records.write_json_atomic(tmp_path / "run.json", data)
    back = json.loads(path.read_text())
    assert back["command"] == ["python", "benchmarks/plan_latency.py", "--T", "2"]
    assert back["reference_ms"] == {"before": 1.5, "after": 2.5} and back["balanced"] is None
    assert {"commit", "dirty", "machine", "started", "finished"} <= set(back)
    assert back["result"]["floors"] == pytest.approx(res["floors"])
    assert back["result"]["seconds"] == pytest.approx(res["seconds"])
    for label, p in res["paired"].items():
        assert back["result"]["paired"][label]["measured - floor"]["mean"] == pytest.approx(p["measured - floor"]["mean"])
    assert back["result"]["configs"]["chd"]["n_diffusion_steps"] == 2
    assert back["result"]["turns"]["seconds"]["chd"] == pytest.approx(res["turns"]["seconds"]["chd"])
