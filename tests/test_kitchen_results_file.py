"""The committed kitchen results files: consistent with themselves and with each other, and the
paper's ordering (CHD > BHD > Diffuser) and the Transformer's repetition traps computed from them.

These read the files, whatever their numbers; the chapter (07) states the reading and guards it.
"""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from chdlite import kitchen_results as R

RESULTS = Path(__file__).parent.parent / "results"
TRANSFORMER = json.loads((RESULTS / "kitchen-default.json").read_text())
DIFFUSION = json.loads((RESULTS / "kitchen-diffusion-default.json").read_text())


def test_the_two_files_scored_the_same_test_problems():
    assert DIFFUSION["episodes"] == TRANSFORMER["episodes"] and DIFFUSION["test_seed"] == TRANSFORMER["test_seed"]
    assert set(DIFFUSION["settings"]) == set(R.setting_names()), "the diffusion file lacks a setting"
    for name in DIFFUSION["settings"]:
        rows = R.joined_rows(TRANSFORMER, DIFFUSION, setting=name)      # raises on other problems
        # the five of the table everywhere, and only the named variants beside them
        assert set(rows) >= {"transformer", "diffuser", "bhd", "chd", "chd-hlx0"}
        assert set(rows) <= {"transformer", *R.PLANNERS}
        assert all(len(r["completed"]) == DIFFUSION["episodes"] for r in rows.values())


def test_rows_agree_with_their_episodes_and_the_guidance_with_its_validation():
    for name, e in DIFFUSION["settings"].items():
        for p, row in e["planners"].items():
            c = np.array(row["completed"])
            assert row["mean"] == pytest.approx(c.mean()) and row["se"] == pytest.approx(c.std(ddof=1) / math.sqrt(len(c)))
            assert ((0 <= c) & (c <= 10)).all()
            if p in R.GUIDED:
                val = {float(k): v for k, v in row["validation_completed"].items()}
                # the scales tried are the grid's, grown exactly as the rule says (none missing, none extra)
                rule = R.rule_scales(val, DIFFUSION["guidance_grid"], DIFFUSION.get("grid_extensions", 0))
                assert sorted(rule) == sorted(val), (name, p, sorted(val))
                best = R.best_scale(val)
                assert row["guidance"]["lambda_g"] == best
                if not p.startswith("bhd"):
                    assert row["guidance"]["lambda_x"] == best


def test_the_stored_paired_differences_are_the_episodes_differences():
    for name, e in DIFFUSION["settings"].items():
        for key, d in e["paired"].items():
            a, b = key.split(" - ")
            diff = np.array(e["planners"][a]["completed"]) - np.array(e["planners"][b]["completed"])
            assert d["mean"] == pytest.approx(diff.mean()) and d["n"] == len(diff)


def test_the_papers_ordering_on_our_numbers():
    """CHD > BHD > Diffuser (Table 1) is reported per setting as a paired difference; the
    'resolved' flag follows the two-standard-error rule."""
    out = R.ordering(TRANSFORMER, DIFFUSION)
    assert set(out) == set(DIFFUSION["settings"])
    for name, d in out.items():
        for key, v in d.items():
            want = key.split(" - ")[0] if v["mean"] > 2 * v["se"] else key.split(" - ")[1] if v["mean"] < -2 * v["se"] else None
            assert v["resolved"] == want


def test_the_grid_edge_file_reruns_exactly_the_choices_at_the_grids_top():
    """results/kitchen-grid-edge-default.json: every pair whose validated scale was the top of the
    main file's grid, trained again and validated on the grid grown by the rule (chapter 7)."""
    edge = json.loads((RESULTS / "kitchen-grid-edge-default.json").read_text())
    pairs = R.grid_edge_pairs(DIFFUSION)
    assert sorted(pairs) == sorted((n, p) for n, e in edge["settings"].items() for p in e["planners"])
    assert edge["grid_extensions"] == R.GRID_EXTENSIONS and edge["guidance_grid"] == DIFFUSION["guidance_grid"]
    assert edge["episodes"] == DIFFUSION["episodes"] and edge["test_seed"] == DIFFUSION["test_seed"]
    for name, e in edge["settings"].items():
        assert e["optimal_length"] == DIFFUSION["settings"][name]["optimal_length"]    # the same test problems
        for p, row in e["planners"].items():
            val = {float(k): v for k, v in row["validation_completed"].items()}
            assert sorted(R.rule_scales(val)) == sorted(val) and row["guidance"]["lambda_g"] == R.best_scale(val)
