"""The exact-posterior argument (chdlite.pair_information), App. D.4's reward measured against a
given subgoal, and the mismatched-pair classifier data."""
import dataclasses

import numpy as np
import pytest
import torch

from chdlite import configs
from chdlite import rewards
from chdlite.classifiers import noisy_classifier_inputs, reward_scale
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import TRANSITION_DIM
from chdlite.hierarchical_data import HierData
from chdlite.pair_information import pair_information, pair_selector


def test_pair_information_matches_the_independent_closed_form():
    # with independent unit-variance entries only the end's own noisy value and the pair's
    # end tell about e: posterior precision 1 + a/(1-a) + a'/(1-a')
    h, a, ap = 4, 0.6, 0.7
    r = pair_information(np.eye(h * TRANSITION_DIM), h, a, ap)
    prec_own, prec_both = 1 + a / (1 - a), 1 + a / (1 - a) + ap / (1 - ap)
    assert r["alpha"] == pytest.approx((ap / (1 - ap)) / prec_both, rel=1e-9)
    assert r["variance_share"] == pytest.approx(1 - prec_own / prec_both, rel=1e-9)
    assert r["end_sd_own"] == pytest.approx(prec_own ** -0.5, rel=1e-9)


def test_correlated_neighbours_make_the_pair_worth_less():
    # a segment whose states move together: its h noisy copies of e leave the pair less to add
    h, D = 8, 8 * TRANSITION_DIM
    rng = np.random.default_rng(0)
    common = rng.normal(size=(D, 3))
    base = np.zeros((D, D))
    for k in range(2):      # x and y of every state share one factor each
        v = np.zeros(D)
        v[k::TRANSITION_DIM] = 1.0
        base += np.outer(v, v)
    sigma = base + 1e-3 * np.eye(D) + 1e-3 * common @ common.T
    smooth = pair_information(sigma, h, 0.5, 0.55)
    indep = pair_information(np.eye(D), h, 0.5, 0.55)
    # one shared factor per coordinate: h own copies and the pair's 2 (start and end) observe it
    a, ap = 0.5 / 0.5, 0.55 / 0.45
    assert smooth["alpha"] == pytest.approx(2 * ap / (1 + h * a + 2 * ap), rel=0.05)
    assert smooth["alpha"] < indep["alpha"]
    assert 0 <= smooth["variance_share"] < indep["variance_share"]


def test_pair_information_refuses_bad_input():
    with pytest.raises(ValueError, match="sigma must be"):
        pair_information(np.eye(5), 4, 0.5, 0.6)
    with pytest.raises(ValueError, match="abar"):
        pair_information(np.eye(4 * TRANSITION_DIM), 4, 1.0, 0.6)
    assert pair_selector(3).sum() == 8


def test_reward_to_subgoal_reached_and_missed():
    seg = np.zeros((2, 5, 2))
    seg[:, :, 0] = np.arange(5) * 0.3                     # moves 0.3 per step along x
    own = rewards.reward_to_subgoal(seg, seg[:, -1], threshold=0.5, pace=0.3)
    w = seg[0]                                            # one window of K=2, h=5
    assert own[0] == rewards.subgoal_segment_rewards(w, 2, 5, 0.5)[0] == -3.0   # 0.9 is the first within 0.5 of 1.2
    far = np.array([[1.2 + 3.0, 0.0], [1.2, 4.0]])       # never within 0.5
    r = rewards.reward_to_subgoal(seg, far, threshold=0.5, pace=0.3)
    np.testing.assert_allclose(r, [-(4 + 3.0 / 0.3), -(4 + np.hypot(0, 4.0) / 0.3)], rtol=1e-6)
    with pytest.raises(ValueError, match="pace"):
        rewards.reward_to_subgoal(seg, far, pace=0.0)
    with pytest.raises(ValueError, match="expects segments"):
        rewards.reward_to_subgoal(seg[0], far)


def test_mismatched_pairs_are_scored_against_the_pair_they_show():
    cfg = configs.get("chd-umaze", ll_subgoal_input="cond", segment_reward="subgoal", cls_goal_input=False,
                      data={"n_steps": 20_000})
    hd, d = HierData(cfg), GaussianDiffusion.for_config(cfg)
    mis = dataclasses.replace(cfg, cls_mismatch=0.5)
    x0, t0, c0, r0 = noisy_classifier_inputs(cfg, d, hd, 512, torch.Generator().manual_seed(3), "segment")
    x1, t1, c1, r1 = noisy_classifier_inputs(mis, d, hd, 512, torch.Generator().manual_seed(3), "segment")
    assert torch.equal(x0, x1) and torch.equal(t0, t1)
    same = (c0 == c1).all(1)
    assert 0.3 < (~same).float().mean() < 0.7
    assert torch.allclose(r1[same], r0[same].float())
    # a matched segment always reaches its own end; a shown pair is mostly missed (R < -(h - 1))
    worst = -1.0
    assert bool((r0 >= worst - 1e-6).all())
    assert float((r1[~same] < worst - 1e-6).float().mean()) > 0.5
    assert reward_scale(cfg) == 1 / (cfg.h - 1)


def test_hl_classifier_regresses_the_return_whatever_the_segment_reward():
    base = configs.get("bhd-umaze", data={"n_steps": 20_000})
    d = GaussianDiffusion.for_config(base)
    targets = []
    for reward in ("subgoal", "goal"):
        cfg = dataclasses.replace(base, segment_reward=reward)
        hd = HierData(cfg)
        targets.append(noisy_classifier_inputs(cfg, d, hd, 64, torch.Generator().manual_seed(0), "hl")[3])
        assert "segment_reward" not in cfg.key("classifier", "hl")
        assert cfg.key("classifier", "segment")["segment_reward"] == reward
    assert torch.equal(targets[0], targets[1])


def test_cls_mismatch_needs_the_subgoal_reward():
    with pytest.raises(ValueError, match="segment_reward='subgoal'"):
        configs.get("chd-umaze", cls_mismatch=0.5, segment_reward="goal")
    with pytest.raises(ValueError, match="cls_mismatch must be"):
        configs.get("chd-umaze", cls_mismatch=1.0)
