"""The mechanism comparison (chdlite.mechanisms) on tiny models: seeds kept apart, rows paired,
settings chosen on validation episodes, coherence measured, the table printed."""
import json

import numpy as np
import pytest

from chdlite import mechanisms
from conftest import TINY_HIER as TINY


@pytest.fixture(scope="module")
def tiny_run(isolated_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("res") / "mech.json"
    rows = ["BHD (HL classifier)", "cond + classifier-free guidance"]
    return mechanisms.run(["umaze"], episodes=3, val_episodes=2, rows=rows, overrides=TINY, out=out,
                          progress=False), out


def test_rows_are_paired_and_settings_chosen_on_validation(tiny_run):
    res, out = tiny_run
    assert res["complete"] and [r["name"] for r in res["rows"]] == ["BHD (HL classifier)",
                                                                    "cond + classifier-free guidance"]
    bhd, cfg = res["rows"]
    np.testing.assert_array_equal(bhd["start_cells"], cfg["start_cells"])
    assert len(cfg["validation"]) == len(mechanisms.CFG_WEIGHTS) and cfg["chosen"] in [v["setting"] for v in cfg["validation"]]
    best = max(v["d4rl_mean"] for v in cfg["validation"])
    assert [v["d4rl_mean"] for v in cfg["validation"] if v["setting"] == cfg["chosen"]][0] == best
    assert cfg["config"].ll_cond_dropout == 0.2 and cfg["config"].ll_guidance_weight == cfg["chosen"]["ll_guidance_weight"]
    (p,) = res["paired"]
    assert p["a"] == "cond + classifier-free guidance" and p["b"] == "BHD (HL classifier)" and p["n"] == 3
    assert len(cfg["coherence"]) == 3 and cfg["coherence"][0]["junction_gap"] is not None
    assert "tracked_wall_contacts" in cfg["coherence"][0]
    saved = json.loads(out.read_text())
    assert saved["complete"] and len(saved["rows"]) == 2
    text = mechanisms.table(out)
    assert "cond + classifier-free guidance" in text and "umaze" in text


def test_validation_and_test_seeds_never_overlap():
    with pytest.raises(ValueError, match="overlap"):
        mechanisms.run(["umaze"], episodes=10, val_episodes=5, seed=0, val_seed=5)
    with pytest.raises(ValueError, match="unknown rows"):
        mechanisms.run(["umaze"], episodes=2, val_episodes=1, rows=["no such row"])
