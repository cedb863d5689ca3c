"""The isolation table (chdlite.isolation) on tiny models: seeds kept apart, every row on the
same episodes, ablations inheriting the chosen settings, effects and repair cases computed."""
import json

import numpy as np
import pytest

from chdlite import isolation
from conftest import TINY_HIER as TINY


@pytest.fixture(scope="module")
def tiny_run(isolated_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("res") / "iso.json"
    return isolation.run(["umaze"], episodes=3, val_episodes=1, overrides=TINY, out=out, progress=False), out


def test_rows_paired_and_ablations_inherit_the_choice(tiny_run):
    res, out = tiny_run
    (m,) = res["mazes"]
    assert set(m["rows"]) == set(isolation.LLS)
    for ll, rows in m["rows"].items():
        assert set(rows) == {"diffuser", "bhd", "chd", "chd[none]", "chd[hl]", "chd[lambda_g=0]"}
        for r in rows.values():
            np.testing.assert_array_equal(r["start_cells"], rows["bhd"]["start_cells"])
            assert len(r["coherence"]) == 3
        sel = m["selection"][f"chd/{ll}"]
        best = max(v["d4rl_mean"] for v in sel["validation"])
        assert [v["d4rl_mean"] for v in sel["validation"] if v["setting"] == sel["chosen"]][0] == best
        assert rows["chd"]["setting"] == sel["chosen"]
        assert rows["chd[lambda_g=0]"]["setting"] == {**sel["chosen"], "lambda_g": 0.0}
        assert rows["chd[hl]"]["setting"]["lambda_g"] == m["selection"]["bhd"]["chosen"]["lambda_g"]
        assert [e["effect"] for e in m["effects"][ll]] == [e for e, _, _ in isolation.EFFECTS]
        assert m["effects"][ll][0]["n"] == 3
        assert set(m["repair"][ll]) >= {"cases", "repaired", "repair_rate"}
    # the faithful LL's grid crosses the guidance settings with the classifier-free weights
    faithful = m["selection"]["chd/faithful"]["grid"]
    assert len(faithful) == len(isolation.LLS["faithful"]["weights"]) * len(isolation.CHD_GRID)
    assert all("ll_guidance_weight" in g for g in faithful)
    saved = json.loads(out.read_text())
    assert saved["complete"] and "hl_x0" in isolation.table(out)


def test_seeds_apart_and_known_lls():
    with pytest.raises(ValueError, match="overlap"):
        isolation.run(["umaze"], episodes=10, val_episodes=5, seed=0, val_seed=5)
    with pytest.raises(ValueError, match="unknown LLs"):
        isolation.run(["umaze"], episodes=2, val_episodes=1, lls=["nope"])


def _split(res, ll):
    part = json.loads(json.dumps(res, default=lambda o: o.tolist()))
    part["lls"] = [ll]
    for m in part["mazes"]:
        for key in ("rows", "effects", "repair"):
            m[key] = {ll: m[key][ll]}
        m["selection"] = {k: v for k, v in m["selection"].items() if k == "bhd" or k == f"chd/{ll}"}
    return part


def test_merge_joins_runs_that_split_the_lls_and_refuses_unpaired_parts(tiny_run):
    res, _ = tiny_run
    a, b = _split(res, "hl_x0"), _split(res, "faithful")
    merged = isolation.merge([a, b])
    whole = json.loads(json.dumps(res, default=lambda o: o.tolist()))
    assert merged["lls"] == ["hl_x0", "faithful"]
    assert merged["mazes"][0]["rows"] == {ll: whole["mazes"][0]["rows"][ll] for ll in merged["lls"]}
    assert merged["mazes"][0]["selection"] == whole["mazes"][0]["selection"]
    assert "faithful" in isolation.table(merged)
    bad = json.loads(json.dumps(b))
    bad["mazes"][0]["rows"]["faithful"]["bhd"]["d4rl"][0] += 1.0
    with pytest.raises(ValueError, match="not paired"):
        isolation.merge([a, bad])
    with pytest.raises(ValueError, match="repeat an LL"):
        isolation.merge([a, a])
    other = dict(b, seed=7)
    with pytest.raises(ValueError, match=r"differs from part 0 in \['seed'\]"):
        isolation.merge([a, other])
    with pytest.raises(ValueError, match="not complete"):
        isolation.merge([a, dict(b, complete=False)])


def test_model_seed_retrains_every_planner_and_is_recorded(isolated_cache, tiny_run, tmp_path):
    res0, _ = tiny_run
    with pytest.raises(ValueError, match="training seed once"):
        isolation.run(["umaze"], episodes=2, val_episodes=1, overrides={**TINY, "seed": 1}, model_seed=1,
                      progress=False)
    res1 = isolation.run(["umaze"], episodes=3, val_episodes=1, overrides=TINY, model_seed=1, lls=["hl_x0"],
                         out=tmp_path / "iso1.json", progress=False)
    assert res1["model_seed"] == 1 and res0["model_seed"] is None
    assert isolation.summary(tmp_path / "iso1.json")["model_seed"] == 1
    assert isolation.table(res1).startswith("training seed 1: ")
    rows0, rows1 = res0["mazes"][0]["rows"]["hl_x0"], res1["mazes"][0]["rows"]["hl_x0"]
    np.testing.assert_array_equal(rows0["bhd"]["start_cells"], rows1["bhd"]["start_cells"])   # same episodes
    # other networks: the flat planner's and BHD's plans (and so their scores or plan lengths) change
    for name in ("diffuser", "bhd"):
        a = [c["path_length"] for c in rows0[name]["coherence"]]
        b = [c["path_length"] for c in rows1[name]["coherence"]]
        assert a != b, name
    # the two training runs side by side: per-run effects as recorded, their mean and spread
    both = isolation.across_training_runs([res0, tmp_path / "iso1.json"])["umaze"]
    assert both["seeds"] == [0, 1] and len(both["rows"]["bhd"]) == 2
    for e in ("schedule", "total"):
        rec = [{"mean": x["mean"], "se": x["se"]} for r in (res0, res1)
               for x in r["mazes"][0]["effects"]["hl_x0"] if x["effect"] == e]
        assert both["effects"][e]["per_seed"] == rec
        means = [x["mean"] for x in rec]
        assert both["effects"][e]["mean"] == pytest.approx(np.mean(means))
        assert both["effects"][e]["se"] == pytest.approx(np.std(means, ddof=1) / np.sqrt(2))
    with pytest.raises(ValueError, match="repeat a training seed"):
        isolation.across_training_runs([res0, res0])
    with pytest.raises(ValueError, match="not the same episodes"):
        isolation.across_training_runs([res0, dict(res1, episodes=4)])
    with pytest.raises(ValueError, match="no 'faithful' LL"):
        isolation.across_training_runs([res0, res1], ll="faithful")
