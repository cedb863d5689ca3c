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
