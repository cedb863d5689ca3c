"""BHD and CHD: the hierarchical split, the reward, tiny trained planners, schedules and ablations."""
import dataclasses
import threading

import numpy as np
import pytest
import torch
from torch import nn

import chdlite
from chdlite import data as data_lib
from chdlite import windows as windows_lib
from chdlite import rewards
from chdlite import classifiers, diagnostics, hierarchical_data
from chdlite.concurrency import Concurrent
from chdlite.diffusion import GaussianDiffusion
from chdlite.planners import bhd, chd

TINY = dict(train_steps=6, cls_train_steps=6, n_diffusion_steps=4, n_subgoals=3, h=8, hl_dim=8, hl_dim_mults=(1, 2),
            ll_dim=8, ll_dim_mults=(1, 2), cls_dim=8, cls_dim_mults=(1, 2), cls_hidden=16, batch_size=4,
            ll_batch_size=4, cls_batch_size=4, data=dict(n_steps=3000), t_max=None)
OBS, GOAL = np.array([-1.0, -1.0, 0.0, 0.0]), np.array([1.0, 1.0])     # U-maze cells (3, 1) -> (1, 3)
T, K, h = 4, 3, 8
L = (K - 1) * (h - 1) + 1


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    path = tmp_path_factory.mktemp("cache")
    mp.setenv("CHDLITE_CACHE", str(path))
    torch.set_num_threads(1)
    yield path
    mp.undo()


@pytest.fixture(scope="module")
def planners(cache):
    b = chdlite.train(chdlite.configs.get("bhd-umaze", **TINY), progress=False)
    c = chdlite.train(chdlite.configs.get("chd-umaze", **TINY), progress=False)
    return b, c


# ------------------------------------------------------------------------------ the split
def _line_window(K, h):
    L = (K - 1) * (h - 1) + 1
    w = np.zeros((L, 6), np.float32)
    w[:, 0] = np.arange(L)                      # x = index: every state is identifiable
    w[:, 5] = -np.arange(L)
    return w


def test_split_shares_endpoints_and_takes_boundary_states():
    assert windows_lib.hierarchical_length(5, 32) == 125 and windows_lib.hierarchical_length(16, 32) == 466
    w = _line_window(4, 5)                      # L = 13
    tau_g, tau_x = windows_lib.hierarchical_split(w, 4, 5)
    assert tau_g.shape == (4, 4) and tau_x.shape == (3, 5, 6)
    np.testing.assert_array_equal(tau_g[:, 0], [0, 4, 8, 12])            # first = start, last = goal
    for i in range(3):
        np.testing.assert_array_equal(tau_x[i, :, 0], np.arange(4 * i, 4 * i + 5))
        np.testing.assert_array_equal(tau_x[i, 0, :4], tau_g[i])            # segment i: g_i ...
        np.testing.assert_array_equal(tau_x[i, -1, :4], tau_g[i + 1])       # ... to g_{i+1}, inclusive
    # batched, numpy and torch alike; and the joined segments give the window back
    tg, tx = windows_lib.hierarchical_split(torch.as_tensor(np.stack([w, w + 1])), 4, 5)
    assert tg.shape == (2, 4, 4) and tx.shape == (2, 3, 5, 6)
    np.testing.assert_array_equal(hierarchical_data.join_segments(tx.reshape(6, 5, 6), 3)[1].numpy(), w + 1)
    with pytest.raises(ValueError, match="shape"):
        windows_lib.hierarchical_split(w[:-1], 4, 5)


def test_hierarchical_windows_on_a_stream(cache):
    demos = data_lib.demonstrations(maze="umaze", n_steps=3000, seed=0, progress=False)
    starts = windows_lib.hierarchical_windows(demos, K, h)
    assert starts[0] == 0 and starts[-1] == 3000 - L and len(starts) == 3000 - L + 1
    w, tau_g, tau_x = windows_lib.stack_hierarchical(demos, starts[[0, 7]], K, h)
    assert w.shape == (2, L, 6) and tau_g.shape == (2, K, 4) and tau_x.shape == (2, K - 1, h, 6)
    np.testing.assert_array_equal(tau_g[1, 1], demos.observations[7 + h - 1])


def test_segment_rewards_count_steps_before_the_goal():
    K, h = 4, 5
    w = _line_window(K, h)                      # moves 1 per step: only the last state is at the goal
    np.testing.assert_array_equal(rewards.segment_rewards(w, K, h), [-4, -4, -4])
    assert rewards.steps_to_goal(w) == 12
    # the agent arrives within 0.5 of the goal at index 6 and stays: k* = 6
    w2 = w.copy()
    w2[6:, 0] = 12.0
    w2[6, 0] = 11.6
    np.testing.assert_array_equal(rewards.segment_rewards(w2, K, h), [-4, -2, 0])
    # already at the goal: nothing to pay; threshold widens the goal
    w3 = np.zeros_like(w)
    np.testing.assert_array_equal(rewards.segment_rewards(w3, K, h), [0, 0, 0])
    np.testing.assert_array_equal(rewards.segment_rewards(w, K, h, threshold=4.0), [-4, -4, 0])
    # batched: [B, N], the sum is minus the steps to the goal
    r = rewards.segment_rewards(np.stack([w, w2, w3]), K, h)
    assert r.shape == (3, 3) and r.dtype == np.float32
    np.testing.assert_array_equal(-r.sum(1), rewards.steps_to_goal(np.stack([w, w2, w3])))
    with pytest.raises(ValueError):
        rewards.segment_rewards(w[:-2], K, h)


def test_chd_ll_training_batch_noises_pairs_one_level_less(cache):
    cfg = chdlite.configs.get("chd-umaze", **TINY)
    hd = hierarchical_data.HierData(cfg)
    d = GaussianDiffusion.for_config(cfg)
    x0, t, pair_t, cond = hierarchical_data.noisy_pair_ll_batch(cfg, d, hd, 64, torch.Generator().manual_seed(0))
    assert x0.shape == (64, h, 6) and pair_t.shape == (64, 8)
    pair0 = torch.cat([x0[:, 0, :4], x0[:, -1, :4]], -1)
    one = t == 1                                 # level t - 1 = 0: the pair is clean
    assert one.any() and torch.equal(pair_t[one], pair0[one])
    # the plan's start (first segments) / goal (last segments) stay clean and are inpainted
    first = cond.mask[:, 0, 0]
    assert first.any() and torch.equal(pair_t[first, :4], pair0[first, :4])
    assert not torch.equal(pair_t[~one & ~first, :4], pair0[~one & ~first, :4])


# ------------------------------------------------------------------------------ planners
def _check_plan(p, planner):
    assert p.states.shape == (L, 4) and p.actions.shape == (L, 2) and p.subgoals.shape == (K, 4)
    assert np.isfinite(p.states).all() and np.isfinite(p.subgoals).all()
    np.testing.assert_allclose(p.states[0], OBS, atol=1e-5)
    np.testing.assert_allclose(p.states[-1], [GOAL[0], GOAL[1], 0, 0], atol=1e-5)
    np.testing.assert_allclose(p.subgoals[0], OBS, atol=1e-5)
    np.testing.assert_allclose(p.subgoals[-1], [GOAL[0], GOAL[1], 0, 0], atol=1e-5)


def test_bhd_plans(planners):
    b, _ = planners
    p = b.plan(OBS, GOAL, seed=0, return_frames=True)
    _check_plan(p, b)
    # BHD inpaints every subgoal into the segments: the joined plan passes exactly through them
    np.testing.assert_allclose(p.states[p.info["subgoal_index"]], p.subgoals, atol=1e-5)
    assert p.info["rounds"] == 2 * T and p.info["classifier_calls"] == T
    assert p.info["subgoal_frames"].shape == (T + 1, K, 4) and p.info["frames"].shape == (T + 1, L, 6)
    np.testing.assert_array_equal(p.states, b.plan(OBS, GOAL, seed=0).states)
    assert not np.array_equal(p.states, b.plan(OBS, GOAL, seed=1).states)


@pytest.mark.parametrize("mode", ["async", "sync"])
def test_chd_plans(planners, mode):
    _, c = planners
    c = c.with_options(schedule_mode=mode)
    p = c.plan(OBS, GOAL, seed=0, return_frames=True)
    _check_plan(p, c)
    assert p.info["rounds"] == (T + 1 if mode == "async" else 2 * T)
    assert p.info["subgoal_frames"].shape == (T + 1, K, 4)
    assert p.info["segment_frames"].shape == (T + 1, K - 1, h, 6)
    np.testing.assert_array_equal(p.states, c.plan(OBS, GOAL, seed=0).states)
    assert not np.array_equal(p.states, c.plan(OBS, GOAL, seed=1).states)


def test_sync_and_async_are_the_same_chain_without_a_classifier(planners):
    _, c = planners
    c0 = c.with_options(classifier="none")
    sync = c0.with_options(schedule_mode="sync").plan(OBS, GOAL, seed=3)
    serial = c0.with_options(parallel="serial").plan(OBS, GOAL, seed=3)
    threads = c0.with_options(parallel="threads").plan(OBS, GOAL, seed=3)
    np.testing.assert_array_equal(sync.states, serial.states)
    np.testing.assert_array_equal(sync.subgoals, serial.subgoals)
    np.testing.assert_allclose(threads.states, serial.states, atol=1e-5)
    eager = c0.with_options(trace=False, parallel="serial").plan(OBS, GOAL, seed=3)
    np.testing.assert_allclose(eager.states, serial.states, atol=1e-5)


def test_chd_with_pair_inpainting_joins_segments_exactly(cache):
    c = chdlite.train(chdlite.configs.get("chd-umaze", **TINY, ll_subgoal_input="cond+inpaint"), progress=False)
    assert c.payloads["ll"]["config"]["ll_input"] == "cond+inpaint"
    for mode in ("async", "sync"):
        p = c.with_options(schedule_mode=mode).plan(OBS, GOAL, seed=0)
        _check_plan(p, c)
        np.testing.assert_allclose(p.states[p.info["subgoal_index"]], p.subgoals, atol=1e-5)


def test_chd_hl_x0_reuses_the_bhd_ll(planners):
    b, _ = planners
    c = chdlite.train(chdlite.configs.get("chd-umaze", **TINY, ll_subgoal_input="hl_x0"), progress=False)
    assert c.payloads["ll"]["path"] == b.payloads["ll"]["path"] and c.payloads["ll"]["from_cache"]
    c0 = c.with_options(classifier="none")
    a = c0.with_options(parallel="serial").plan(OBS, GOAL, seed=2)
    s = c0.with_options(schedule_mode="sync").plan(OBS, GOAL, seed=2)
    np.testing.assert_array_equal(a.states, s.states)
    _check_plan(a, c)
    np.testing.assert_allclose(a.states[a.info["subgoal_index"]], a.subgoals, atol=1e-5)


def test_round_halves_really_run_concurrently():
    import time

    def nap():
        time.sleep(0.15)          # releases the GIL, like a traced network or a torch op
        return threading.get_ident()

    pair = Concurrent("threads")
    pair(nap, nap)                # start the worker
    t0 = time.perf_counter()
    a, b = pair(nap, nap)
    assert time.perf_counter() - t0 < 0.25 and a != b
    t0 = time.perf_counter()
    a, b = Concurrent("serial")(nap, nap)
    assert time.perf_counter() - t0 >= 0.3 and a == b
    before = torch.get_num_threads()
    with Concurrent("threads", intra_op_threads=1).session():
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    pair.close()


class ToySegment(nn.Module):
    """log p = mean x of the segment plus the x of its two subgoals (normalised units)."""

    def forward(self, x, t, cond):
        return x[:, :, 0].mean(1) + cond[:, 0] + cond[:, 4]


class ToyHL(nn.Module):
    def forward(self, x, t, cond=None):
        return x[:, :, 0].mean(1)


def _with_toy(planner, **kw):
    p = planner.with_options(**kw)
    p.classifiers = {"segment": ToySegment(), "hl": ToyHL()}
    return p


def test_guidance_raises_the_toy_classifier(planners):
    b, c = planners
    seeds = range(3)

    def seg_x(p):   # the toy's value on the final segments: their mean x (env units)
        return p.info["segment_frames"][-1, :, :, 0].mean()

    for mode in ("async", "sync"):
        free = [seg_x(_with_toy(c, classifier="none", schedule_mode=mode).plan(OBS, GOAL, s, True)) for s in seeds]
        ll = [seg_x(_with_toy(c, classifier="segment", lambda_x=3.0, lambda_g=0.0,
                              schedule_mode=mode).plan(OBS, GOAL, s, True)) for s in seeds]
        assert np.mean(ll) > np.mean(free) + 0.05, mode
        # LL -> HL feedback alone (lambda_x = 0) moves the inner subgoal
        free_g = [_with_toy(c, classifier="none", schedule_mode=mode).plan(OBS, GOAL, s).subgoals[1, 0] for s in seeds]
        fb_g = [_with_toy(c, classifier="segment", lambda_x=0.0, lambda_g=3.0,
                          schedule_mode=mode).plan(OBS, GOAL, s).subgoals[1, 0] for s in seeds]
        assert np.mean(fb_g) > np.mean(free_g) + 0.05, mode
    # BHD's HL classifier moves its subgoals
    free = [_with_toy(b, classifier="none").plan(OBS, GOAL, s).subgoals[1, 0] for s in seeds]
    guided = [_with_toy(b, classifier="hl", lambda_g=3.0).plan(OBS, GOAL, s).subgoals[1, 0] for s in seeds]
    assert np.mean(guided) > np.mean(free) + 0.05


def test_ablations_do_not_retrain(planners):
    b, c = planners
    assert c.payloads["hl"]["path"] == b.payloads["hl"]["path"]          # one HL serves both
    cfg = dataclasses.replace(c.cfg, lambda_g=0.0, lambda_x=0.5, schedule_mode="sync", t_max=2, parallel="serial")
    again = chdlite.train(cfg, progress=False)
    assert all(p["from_cache"] for p in again.payloads.values())
    assert not np.array_equal(again.plan(OBS, GOAL, 0).states, c.plan(OBS, GOAL, 0).states)
    # a classifier mode not trained yet trains that classifier only
    traj = c.with_options(classifier="trajectory")
    assert traj.payloads["classifier-trajectory"]["path"] != c.payloads["classifier-segment"]["path"]
    p = traj.plan(OBS, GOAL, seed=0)
    _check_plan(p, traj)
    again = chdlite.train(dataclasses.replace(c.cfg, classifier="trajectory"), progress=False)
    assert all(p["from_cache"] for p in again.payloads.values())
    hl_only = c.with_options(classifier="hl").plan(OBS, GOAL, seed=0)
    assert hl_only.info["rounds"] == T + 1 and hl_only.info["classifier_calls"] == T


def test_bad_inputs_are_clear_errors(planners):
    b, c = planners
    for planner in (b, c):
        with pytest.raises(ValueError, match="obs"):
            planner.plan(np.zeros(3), GOAL)
        with pytest.raises(ValueError, match="goal_xy"):
            planner.plan(OBS, np.array([np.nan, 1.0]))
    with pytest.raises(ValueError, match="classifier mode"):
        chdlite.configs.get("chd-umaze", classifier="segmentwise")
    with pytest.raises(ValueError, match="classifier"):
        chdlite.configs.get("bhd-umaze", classifier="segment")
    with pytest.raises(ValueError, match="schedule_mode"):
        chdlite.configs.get("chd-umaze", schedule_mode="parallel")
    with pytest.raises(TypeError, match="sampling fields"):
        c.with_options(h=16)
    with pytest.raises(ValueError, match="kind"):
        bhd.train(chdlite.configs.get("chd-umaze", **TINY), progress=False)


def test_registered_configs_follow_the_paper():
    for maze, k in (("umaze", 5), ("medium", 12), ("large", 16)):
        for kind in ("bhd", "chd"):
            for budget in ("default", "full"):
                cfg = chdlite.configs.get(f"{kind}-{maze}", budget)
                assert (cfg.kind, cfg.n_subgoals, cfg.h, cfg.n_diffusion_steps) == (kind, k, 32, 32)
    cfg = chdlite.configs.get("chd-umaze")
    # sampling fields stay out of every cache key
    other = dataclasses.replace(cfg, lambda_g=0.0, schedule_mode="sync", classifier="trajectory", t_max=None)
    assert other.hl_key() == cfg.hl_key() and other.ll_key() == cfg.ll_key()
    assert other.classifier_key("segment") == cfg.classifier_key("segment")
    # the default CHD LL ("hl_x0") is BHD's LL: one checkpoint; the paper's "cond" LL is its own model
    assert cfg.ll_subgoal_input == "hl_x0"
    assert cfg.ll_key() == chdlite.configs.get("bhd-umaze").ll_key()
    assert chdlite.configs.get("chd-umaze", ll_subgoal_input="cond").ll_key() != cfg.ll_key()


# ------------------------------------------------------------------------------ diagnostics and options
def test_bhd_fills_given_subgoals_and_rejects_bad_ones(planners):
    b, _ = planners
    p = b.with_options(classifier="none").plan(OBS, GOAL, seed=0)
    sub = p.subgoals.copy()
    sub[1, :2] += 0.3                                   # move the inner subgoal
    q = b.with_options(classifier="none").plan(OBS, GOAL, seed=0, subgoals=sub)
    assert q.info["hl_calls"] == 0 and q.info["rounds"] == T
    np.testing.assert_allclose(q.subgoals, sub, atol=1e-4)       # kept, not re-planned
    np.testing.assert_allclose(q.states[h - 1, :2], sub[1, :2], atol=1e-4)   # the LL inpaints them
    with pytest.raises(ValueError, match="shape"):
        b.plan(OBS, GOAL, subgoals=sub[:2])
    bad = sub.copy()
    bad[0, :2] += 1.0
    with pytest.raises(ValueError, match="first subgoal"):
        b.plan(OBS, GOAL, subgoals=bad)
    nan = sub.copy()
    nan[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        b.plan(OBS, GOAL, subgoals=nan)


def test_classifier_accuracy_reports_r2_per_level(planners):
    b, c = planners
    r2 = diagnostics.classifier_accuracy(b, "hl", levels=[0, T], n=32)
    assert set(r2) == {0, T} and all(np.isfinite(v) and v <= 1.0 for v in r2.values())
    with pytest.raises(ValueError, match="not loaded"):
        diagnostics.classifier_accuracy(b, "trajectory")
    with pytest.raises(ValueError, match="outside"):
        diagnostics.classifier_accuracy(c, "segment", levels=[T + 1], n=8)


def test_segment_classifier_reads_the_goal_only_when_asked(cache):
    cfg = chdlite.configs.get("chd-umaze", **TINY)
    # App. E.1's reward counts steps before the goal, which the segment and its pair cannot tell
    assert cfg.cls_goal_input and cfg.segment_reward == "goal"
    with_goal = classifiers.build_classifier(cfg, "segment")
    without = classifiers.build_classifier(dataclasses.replace(cfg, cls_goal_input=False), "segment")
    assert with_goal.embed.cond_dim == 12 and without.embed.cond_dim == 8
    assert cfg.classifier_key("segment") != dataclasses.replace(cfg, cls_goal_input=False).classifier_key("segment")
    # the HL classifier never reads it (its input holds the goal already): same key either way
    assert cfg.classifier_key("hl") == dataclasses.replace(cfg, cls_goal_input=False).classifier_key("hl")
    tau_g = torch.randn(2, K, 4)
    cond = classifiers.segment_classifier_cond(tau_g, True)
    assert cond.shape == (2 * (K - 1), 12)
    torch.testing.assert_close(cond[:, 8:], tau_g[:, -1:].expand(2, K - 1, 4).reshape(-1, 4))


def test_cond_diagnostics_need_the_cond_ll_and_measure_it(cache):
    faithful = chdlite.train(chdlite.configs.get("chd-umaze", **TINY, ll_subgoal_input="cond"), progress=False)
    rel = diagnostics.cond_reliance(faithful, levels=[1, T], n=16)
    assert rel["levels"] == [1, T] and len(rel["alpha"]) == 2 and all(np.isfinite(rel["alpha"]))
    adh = diagnostics.subgoal_adherence(faithful, n=4, chain="forward")
    assert adh["end_error"].shape == (4, K - 2) and adh["junction_gap"].shape == (4, K - 2)
    assert np.all(adh["end_error"] >= 0)
    with pytest.raises(ValueError, match="chain"):
        diagnostics.subgoal_adherence(faithful, chain="noisy")
    default = chdlite.train(chdlite.configs.get("chd-umaze", **TINY), progress=False)
    with pytest.raises(ValueError, match="'cond' LL"):
        diagnostics.cond_reliance(default)
    # an LL trained with condition dropout (classifier-free guidance) reads the pair and a flag
    cfg_ll = chdlite.train(chdlite.configs.get("chd-umaze", **TINY, ll_subgoal_input="cond",
                                               ll_cond_dropout=0.2), progress=False)
    assert cfg_ll.ll_cond_from_pairs(torch.zeros(3, 8))[0].shape == (3, 9)
    assert np.all(np.isfinite(diagnostics.cond_reliance(cfg_ll, levels=[1], n=8)["alpha"]))
    assert diagnostics.subgoal_adherence(cfg_ll, n=2)["end_error"].shape == (2, K - 2)


def test_hierarchical_snapshots_give_earlier_planners(cache):
    cfg = chdlite.configs.get("bhd-umaze", **dict(TINY, snapshot_every=3))
    b = chdlite.train(cfg, progress=False)
    assert b.snapshots() == [3, 6]
    early = b.at_snapshot(3)
    assert early.cfg == b.cfg and early.classifiers is b.classifiers
    w_early = next(early.ll.parameters()).detach()
    w_final = next(b.ll.parameters()).detach()
    assert not torch.equal(w_early, w_final)
    assert early.plan(OBS, GOAL, seed=0).states.shape == (L, 4)
    with pytest.raises(ValueError, match="no HL/LL snapshot"):
        b.at_snapshot(4)
    assert chdlite.configs.get("bhd-umaze", **TINY).hl_key() != cfg.hl_key()   # a model field


def test_with_options_leaves_the_original_planner_alone(planners):
    _, c = planners
    before = (set(c.classifiers), set(c.payloads))
    other = c.with_options(classifier="trajectory")
    assert "trajectory" in other.classifiers and "classifier-trajectory" in other.payloads
    assert (set(c.classifiers), set(c.payloads)) == before
    assert other.hl is c.hl and other.ll is c.ll          # the networks are shared, not copied


def test_plan_context_writes_the_plans_endpoints(planners):
    _, c = planners
    tau_g = torch.zeros(1, c.cfg.n_subgoals, 4)
    tau_x = torch.zeros(c.cfg.n_segments, c.cfg.h, 6)
    s0, sg = torch.full((1, 4), 0.25), torch.full((1, 4), -0.5)
    g, x = c.context(s0, sg).inpaint(tau_g, tau_x)
    assert torch.equal(g[0, 0], s0[0]) and torch.equal(g[0, -1], sg[0])
    assert torch.equal(x[0, 0, :4], s0[0]) and torch.equal(x[-1, -1, :4], sg[0])
    assert float(x[1:-1].abs().sum()) == 0.0            # inner segments are left alone
    assert not hasattr(c, "_cond_g") and not hasattr(c, "_cond_x")   # nothing per-plan on the planner


def test_hooks_are_passed_in_not_patched(planners):
    _, c = planners
    seen = []

    def my_hl_guidance(mean_g, var_g, dlogp_dg, t):
        seen.append(t)
        return c.guide_hl_async(mean_g, var_g, dlogp_dg, t)

    mine = c.with_options(hl_guidance=my_hl_guidance, parallel="serial")
    a, b = mine.plan(OBS, GOAL, seed=5), c.with_options(parallel="serial").plan(OBS, GOAL, seed=5)
    np.testing.assert_array_equal(a.states, b.states)                   # the library's own step, passed in
    assert seen and min(seen) >= 1 and "hl_guidance" not in c.hooks      # called; the original untouched
    # a hook survives further options, None restores the planner's method
    assert mine.with_options(lambda_x=0.5).hooks["hl_guidance"] is my_hl_guidance
    assert "hl_guidance" not in mine.with_options(hl_guidance=None).hooks
    # log_p receives inputs with the start and goal written in
    starts = []

    def my_log_p(tau_g, tau_x, s):
        starts.append(tau_g[0, 0].clone())
        return c.log_p_optimal(tau_g, tau_x, s)

    q = c.with_options(log_p=my_log_p, parallel="serial").plan(OBS, GOAL, seed=5)
    np.testing.assert_array_equal(q.states, b.states)
    s0, _ = c.domain.endpoints(OBS, GOAL)
    assert starts and all(torch.equal(v, s0[0]) for v in starts)
    with pytest.raises(TypeError, match="hooks"):
        c.with_options(guide_ll=lambda *a: a[0])
    with pytest.raises(TypeError, match="hooks"):
        planners[0].with_options(hl_guidance=my_hl_guidance)             # BHD has no such hook


def test_one_planner_plans_from_two_threads(planners):
    _, c = planners
    c = c.with_options(parallel="serial")
    want = {s: c.plan(OBS, GOAL, seed=s).states for s in range(4)}
    got, errors = {}, []

    def work(seeds):
        try:
            for s in seeds:
                got[s] = c.plan(OBS, GOAL, seed=s).states
        except Exception as e:          # noqa: BLE001 (reported below)
            errors.append(e)

    threads = [threading.Thread(target=work, args=(seeds,)) for seeds in ([0, 1], [2, 3])]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    for s in range(4):
        np.testing.assert_allclose(got[s], want[s], atol=1e-6)


def test_classifier_free_guidance_on_the_pair(cache):
    cfg = chdlite.configs.get("chd-umaze", **TINY, ll_subgoal_input="cond", ll_cond_dropout=0.5)
    hd = hierarchical_data.HierData(cfg)
    d = GaussianDiffusion.for_config(cfg)
    x0, t, cond, _ = hierarchical_data.noisy_pair_ll_batch(cfg, d, hd, 256, torch.Generator().manual_seed(0))
    assert cond.shape == (256, 9)
    flag = cond[:, -1]
    assert set(flag.tolist()) == {0.0, 1.0} and 0.3 < float(flag.mean()) < 0.7     # about half dropped
    assert float(cond[flag == 0].abs().sum()) == 0.0                                 # a dropped pair is zeros
    c = chdlite.train(cfg, progress=False)
    assert c.ll.embed.cond_dim == 9 and c.payloads["ll"]["config"]["ll_cond_dropout"] == 0.5
    plain = c.with_options(classifier="none", parallel="serial")
    a = plain.plan(OBS, GOAL, seed=1)
    np.testing.assert_array_equal(a.states, plain.with_options(ll_guidance_weight=1.0).plan(OBS, GOAL, seed=1).states)
    b = plain.with_options(ll_guidance_weight=3.0).plan(OBS, GOAL, seed=1)
    _check_plan(b, c)
    assert not np.allclose(a.states, b.states)
    # w = 0 is the LL without its pair
    tau_x = torch.randn(K - 1, h, 6)
    tt = torch.full((K - 1,), 2)
    tau_g = torch.randn(1, K, 4)
    w0 = plain.with_options(ll_guidance_weight=0.0)
    with torch.no_grad():
        torch.testing.assert_close(w0.ll_output(tau_x, tt, tau_g), c.ll(tau_x, tt, torch.zeros(K - 1, 9)))
    with pytest.raises(ValueError, match="ll_cond_dropout"):
        chdlite.configs.get("chd-umaze", ll_subgoal_input="cond", ll_guidance_weight=2.0)
    with pytest.raises(ValueError, match="inpainting LL"):
        chdlite.configs.get("chd-umaze", ll_cond_dropout=0.2)          # the default "hl_x0" LL reads no noisy pair


def test_subgoal_segment_reward_counts_steps_to_the_own_subgoal(cache):
    K, h = 4, 5
    w = _line_window(K, h)                      # moves 1 per step: a segment reaches its end at its last state
    np.testing.assert_array_equal(rewards.segment_rewards(w, K, h, target="subgoal"), [-4, -4, -4])
    # segment 1 (steps 4..8) sits on its own subgoal (x = 8) from step 5 on; segment 0 is unchanged
    w2 = w.copy()
    w2[5:9, 0] = 8.0
    np.testing.assert_array_equal(rewards.segment_rewards(w2, K, h, target="subgoal"), [-4, -1, -4])
    # the goal-counting reward pays for every step before the goal; this one only for the own segment's
    w3 = w.copy()
    w3[:, 0] = 0.0                              # never moves: each segment is at its subgoal already
    np.testing.assert_array_equal(rewards.segment_rewards(w3, K, h, target="subgoal"), [0, 0, 0])
    np.testing.assert_array_equal(rewards.segment_rewards(w3, K, h, target="goal"), [0, 0, 0])
    w4 = w.copy()
    w4[:9, 0] = 0.0                             # stands still for two segments, then walks to the goal
    np.testing.assert_array_equal(rewards.segment_rewards(w4, K, h, target="subgoal"), [0, 0, -4])
    np.testing.assert_array_equal(rewards.segment_rewards(w4, K, h, target="goal"), [-4, -4, -4])
    r = rewards.segment_rewards(np.stack([w, w2]), K, h, target="subgoal")
    assert r.shape == (2, 3) and r.dtype == np.float32
    with pytest.raises(ValueError, match="target"):
        rewards.segment_rewards(w, K, h, target="horizon")
    # the config's choice reaches the classifier's data and key
    cfg = chdlite.configs.get("chd-umaze", **TINY)
    assert cfg.segment_reward == "goal"                    # App. E.1's reading is the default
    sub = dataclasses.replace(cfg, segment_reward="subgoal", cls_goal_input=False)
    assert cfg.key("classifier", "segment") != sub.key("classifier", "segment") and cfg.key("ll") == sub.key("ll")
    hd = hierarchical_data.HierData(sub)
    s = hd.starts[:8]
    raw = hd.raw[s[:, None] + np.arange(hd.L)[None], :2]
    np.testing.assert_array_equal(hd.rewards(s), rewards.subgoal_segment_rewards(raw, hd.K, hd.h))
    with pytest.raises(ValueError, match="segment_reward"):
        chdlite.configs.get("chd-umaze", segment_reward="steps")


def test_with_segment_endpoints_writes_what_the_inpainting_condition_writes():
    g = torch.randn(2, 5, 4, generator=torch.Generator().manual_seed(0))
    x = torch.randn(8, 32, 6, generator=torch.Generator().manual_seed(1))
    fast = hierarchical_data.with_segment_endpoints(x, g)
    assert torch.equal(fast, hierarchical_data.segment_endpoint_condition(g, 32)(x))
    assert torch.equal(fast[3, 0, :4], g[0, 3]) and torch.equal(fast[3, -1, :4], g[0, 4])
    assert torch.equal(fast[:, 1:-1], x[:, 1:-1]) and not torch.equal(x, fast)     # x itself untouched
    with pytest.raises(ValueError, match="segments"):
        hierarchical_data.with_segment_endpoints(x[:7], g)
