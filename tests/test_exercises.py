"""The exercises' checks (chdlite.exercises): they pass the reference solutions, fail the
untouched stubs of the notebooks with "not implemented yet", and name plausible mistakes.

No training and no trained model: random tensors, a small random ValueNet and a fake planner.
"""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import jupytext
import numpy as np
import pytest
import torch

import chdlite
from chdlite import exercises as E
from chdlite import exercises_schedule as ES
from chdlite import exercises_sweep as EW
from chdlite.exercises_alg2 import check_coupled_round
from chdlite.exercises_kitchen import check_unreached_segments

REPO = Path(__file__).resolve().parents[1]
EX = REPO / "exercises"

NOTEBOOKS = {
    "async_hl_guidance": ("ex1_ll_to_hl_feedback", E.check_async_hl_guidance),
    "segment_log_p": ("ex2_segment_vs_trajectory", E.check_segment_log_p),
    "async_schedule": ("ex3_sync_vs_async", ES.check_async_schedule),
    "lambda_sweep": ("ex4_lambda_sweep", EW.check_lambda_sweep),
    "coupled_round": ("ex5_coupled_round", check_coupled_round),
    "unreached_segments": ("ex6_kitchen_feedback", check_unreached_segments),
}


def _solutions():
    spec = importlib.util.spec_from_file_location("exercise_solutions", EX / "solutions.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


S = _solutions()


def _stub(notebook: str, name: str):
    """The function ``name`` defined by the stub-tagged cell of exercises/<notebook>.md."""
    nb = jupytext.read(EX / f"{notebook}.md")
    cells = [c for c in nb.cells if c.cell_type == "code" and "stub" in c.metadata.get("tags", [])]
    assert len(cells) == 1, f"{notebook}.md must have exactly one stub-tagged cell, found {len(cells)}"
    namespace: dict = {}
    exec(compile(cells[0].source, f"{notebook}.md:stub", "exec"), namespace)
    assert callable(namespace.get(name)), f"the stub cell of {notebook}.md does not define {name}"
    return namespace[name]


# ---------------------------------------------------------------- all six

@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_reference_solution_passes(name):
    check = NOTEBOOKS[name][1]
    result = check(getattr(S, name))
    assert result, str(result)
    assert result.passed is True and isinstance(result.message, str)


@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_untouched_stub_fails_as_not_implemented(name):
    notebook, check = NOTEBOOKS[name]
    result = check(_stub(notebook, name))
    assert not result
    assert result.message.startswith("not implemented yet"), result.message


@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_notebook_calls_its_check_and_falls_back_on_the_solution(name):
    notebook, check = NOTEBOOKS[name]
    text = (EX / f"{notebook}.md").read_text(encoding="utf-8")
    assert f"{check.__name__}({name})" in text
    assert f"solutions.{name}" in text


def test_check_result_prints_and_is_falsy_when_failed():
    r = E.CheckResult(False, "why")
    assert not r and str(r) == "NOT YET: why"
    assert E.CheckResult(True, "fine") and str(E.CheckResult(True, "fine")).startswith("PASSED")


def test_a_check_never_raises():
    def boom(*args, **kwargs):
        raise RuntimeError("kaput")

    for _, check in NOTEBOOKS.values():
        r = check(boom)
        assert not r and "RuntimeError" in r.message and "kaput" in r.message
    assert not ES.check_async_schedule("not a function")


# ---------------------------------------------------------------- exercise 1

@pytest.mark.parametrize("wrong, words", [
    (lambda m, v, g, b, lam: m + lam * v * g, "sqrt(1 - beta_t) chain-rule factor"),
    (lambda m, v, g, b, lam: m + lam * v * (1 - b) * g, "square root"),
    (lambda m, v, g, b, lam: m - lam * v * math.sqrt(1 - b) * g, "sign is flipped"),
    (lambda m, v, g, b, lam: m + lam * math.sqrt(1 - b) * g, "variance Sigma^g_t is missing"),
    (lambda m, v, g, b, lam: m + v * math.sqrt(1 - b) * g, "lambda_g is missing"),
    (lambda m, v, g, b, lam: lam * v * math.sqrt(1 - b) * g, "guidance shift only"),
    (lambda m, v, g, b, lam: m.add_(lam * v * math.sqrt(1 - b) * g), "modified in place"),
])
def test_guidance_names_the_mistake(wrong, words):
    r = E.check_async_hl_guidance(wrong)
    assert not r and words in r.message, r.message


# ---------------------------------------------------------------- exercise 2

def _pairs(tau_g):
    return torch.cat([tau_g[:, :-1], tau_g[:, 1:]], dim=-1).reshape(-1, 8)


def _tt(tau_x, t):
    return torch.full((tau_x.shape[0],), t, dtype=torch.long)


@pytest.mark.parametrize("wrong, words", [
    (lambda net, g, x, t, N: net(x, _tt(x, t), _pairs(g)).reshape(-1, N).mean(1), "SUM over segments"),
    (lambda net, g, x, t, N: net(x, _tt(x, t), _pairs(g)).reshape(N, -1).sum(0), "plan-major"),
    (lambda net, g, x, t, N: net(x, _tt(x, t), torch.cat([g[:, 1:], g[:, :-1]], -1).reshape(-1, 8))
     .reshape(-1, N).sum(1), "wrong order"),
    (lambda net, g, x, t, N: net(x, _tt(x, 0), _pairs(g)).reshape(-1, N).sum(1), "level t was not passed"),
    (lambda net, g, x, t, N: (x.shape[1] - 1) * net(x, _tt(x, t), _pairs(g)).reshape(-1, N).sum(1), "raw sum"),
    (lambda net, g, x, t, N: 31 * net(x, _tt(x, t), _pairs(g)).reshape(-1, N).sum(1), "constant factor"),
    (lambda net, g, x, t, N: net(x, _tt(x, t), _pairs(g)), "per-segment terms"),
    (lambda net, g, x, t, N: net(x, _tt(x, t), _pairs(g).detach()).reshape(-1, N).sum(1), "gradient with respect to tau_g"),
    (lambda net, g, x, t, N: net(x, _tt(x, t), _pairs(g)).reshape(-1, N).sum(1).detach(), "not differentiable"),
])
def test_segment_classifier_names_the_mistake(wrong, words):
    r = E.check_segment_log_p(wrong)
    assert not r and words in r.message, r.message


# ---------------------------------------------------------------- exercise 3

def test_sync_schedule_is_valid_but_not_minimal():
    for T in (1, 2, 5):
        assert ES.schedule_problems(S.sync_schedule(T), T) == []
        assert len(S.sync_schedule(T)) == 2 * T
    r = ES.check_async_schedule(S.sync_schedule)
    assert not r and "synchronous" in r.message and "T + 1" in r.message, r.message


def test_expected_async_schedule_literally():
    assert S.async_schedule(3) == [[("hl", 3)], [("hl", 2), ("ll", 3)], [("hl", 1), ("ll", 2)], [("ll", 1)]]


@pytest.mark.parametrize("wrong, words", [
    # LL step t next to HL step t: it needs tau^g_{t-1}, HL step t's output
    (lambda T: [[("hl", t), ("ll", t)] for t in range(T, 0, -1)], "must come after ('hl'"),
    # the LL chain runs backwards
    (lambda T: [[("hl", t)] for t in range(T, 0, -1)] + [[("ll", t)] for t in range(1, T + 1)],
     "must come after ('ll'"),
    # one step forgotten
    (lambda T: [[("hl", T)]] + [[("hl", t), ("ll", t + 1)] for t in range(T - 1, 0, -1)], "('ll', 1) is missing"),
    # two HL steps in one round
    (lambda T: [[("hl", T), ("hl", T - 1)] if T > 1 else [("hl", 1)]]
     + [[("hl", t), ("ll", t + 2)] for t in range(T - 2, 0, -1)] + [[("ll", 2)], [("ll", 1)]], "HL steps"),
    # indices off by one (T-1 .. 0)
    (lambda T: [[("hl", T - 1)]] + [[("hl", t - 1), ("ll", t)] for t in range(T - 1, 0, -1)] + [[("ll", 0)]],
     "is not a step"),
    # an empty round
    (lambda T: [[]] + S.async_schedule(T), "is empty"),
    # not even a schedule
    (lambda T: [("hl", T), ("ll", T)], "list of ROUNDS"),
    (lambda T: ["hl", "ll"], "must be a list of steps"),
])
def test_schedule_names_the_mistake(wrong, words):
    r = ES.check_async_schedule(wrong)
    assert not r and words in r.message, r.message


# ---------------------------------------------------------------- exercise 4

def _sweep(seed_of, planner_of=lambda p, lam: p.with_options(lambda_g=lam), reference=False, episodes_of=None):
    def fn(planner, lambdas, env_id, episodes, seed):
        return {float(lam): chdlite.evaluate(planner_of(planner, lam), env_id,
                                             episodes=episodes if episodes_of is None else episodes_of(episodes),
                                             seed=seed_of(seed, i, episodes), reference=reference, progress=False)
                for i, lam in enumerate(lambdas)}
    return fn


@pytest.mark.parametrize("wrong, words", [
    (_sweep(lambda seed, i, n: seed + i * n), "for EVERY lambda"),            # fresh episodes per lambda
    (_sweep(lambda seed, i, n: seed + i), "paired"),
    (_sweep(lambda seed, i, n: seed, planner_of=lambda p, lam: p), "did you evaluate `planner`"),
    (_sweep(lambda seed, i, n: seed, episodes_of=lambda n: n + 1), "episodes"),
    (lambda planner, lambdas, env_id, episodes, seed: [], "must return a dict"),
])
def test_sweep_names_the_mistake(wrong, words):
    r = EW.check_lambda_sweep(wrong)
    assert not r and words in r.message, r.message


def test_fake_planner_remembers_lambda_and_plans_a_line():
    p = EW.FakeSweepPlanner(lambda_g=1.0)
    q = p.with_options(lambda_g=0.25)
    assert p.lambda_g == 1.0 and q.lambda_g == 0.25
    plan = q.plan(np.array([1.0, 1.0, 0.0, 0.0]), np.array([3.0, 1.0]), seed=4)
    assert isinstance(plan, chdlite.Plan) and plan.info == {"lambda_g": 0.25, "seed": 4}
    assert np.allclose(plan.states[0], [1, 1, 0, 0]) and np.allclose(plan.states[-1], [3, 1, 0, 0])
    assert p.calls == [(0.25, 4)]
    with pytest.raises(TypeError):
        p.with_options(train_steps=3)


def test_coupled_round_check_names_a_missing_hl_guidance():
    def no_hl(planner, ctx, z, t, tau_g, tau_x, g_up, x0_up):
        d, c = planner.diffusion, planner.cfg
        post_g, mean_g = planner.hl_step_mean(tau_g, t, None, ctx)
        post_x = planner.ll_step_mean(tau_x, t + 1, tau_g, g_up, x0_up)
        mean_x = post_x.mean
        if planner.coupled_active(t):
            for _ in range(c.n_guide_steps):
                _, _, grad_x = planner.coupled_gradients(tau_g, mean_x, t, ctx)
                mean_x = planner.guide_ll(mean_x, post_x.guide_var, grad_x, ctx)
        return (d.step(post_g, t, mean=mean_g, noise=z.z_g[t], condition=ctx.cond_g).x,
                d.step(post_x, t + 1, mean=mean_x, noise=z.z_x[t + 1], condition=ctx.cond_x).x, post_g.x0)

    r = check_coupled_round(no_hl)
    assert not r and "never moves the HL mean" in r.message
    r = check_coupled_round(lambda *a: (None, None))
    assert not r and "three tensors" in r.message
