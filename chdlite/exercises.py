"""Checks for the exercises in ``exercises/`` (four ablations of CHD's HL-LL coupling).

Each ``check_*`` function takes the learner's function, runs it on small independent inputs
(random tensors, a small randomly initialised :class:`chdlite.nets.ValueNet`, a duck-typed fake
planner) and returns a :class:`CheckResult`. A check never raises on a wrong answer: a stub that
raises ``NotImplementedError`` gives ``passed=False`` and a message starting with
"not implemented yet", any other mistake a message that says what was wrong.

=====================================  ==========================================================
check                                  paper
=====================================  ==========================================================
:func:`check_async_hl_guidance`        Eqs. (10)–(11), Sec. 3.2 / Appendix D.3
:func:`check_segment_log_p`            Eq. (13), Sec. 3.2 / Appendix D.4
:func:`check_async_schedule`           Eq. (9) and Algorithm 2 (CHD Sampling)
:func:`check_lambda_sweep`             the guidance scale lambda^g of Eq. (10)
``check_coupled_round``               one round of Algorithm 2 (``chdlite.exercises_alg2``)
=====================================  ==========================================================

The checks do not import the reference solutions (``exercises/solutions.py``); each computes
the expected answer its own way.
"""
from __future__ import annotations

import math
from typing import List, Optional

import numpy as np
import torch

from chdlite.checks import CheckResult, Raised as _Raised, call as _call, close as _close
from chdlite.checks import fail as _fail, guarded as _guarded, ok as _ok, tensor_result as _tensor_result

__all__ = ["CheckResult", "check_async_hl_guidance", "check_segment_log_p", "check_async_schedule",
           "schedule_problems", "check_lambda_sweep", "FakeSweepPlanner"]

Tensor = torch.Tensor


# ============================================================================ exercise 1
@_guarded
def check_async_hl_guidance(fn) -> CheckResult:
    """Check ``fn(mean_g, var_g, grad_g, beta_t, lambda_g) -> Tensor``, the asynchronous HL
    guidance of Eqs. (10)–(11):

        mu_theta_g(tau^g_t, t) + lambda_g * Sigma^g_t * sqrt(1 - beta_t) * grad_{tau^g} log p_phi(O | tau^g_t, mu_theta_x)

    on random tensors (elementwise and broadcast variances, several beta_t and lambda_g)."""
    g = torch.Generator().manual_seed(1234)
    K = 5

    def case(B, var_shape, beta, lam):
        mean = torch.randn(B, K, 4, generator=g)
        var = 0.05 + torch.rand(*var_shape, generator=g)
        grad = torch.randn(B, K, 4, generator=g)
        return mean, var, grad, beta, lam

    def expected(mean, var, grad, beta, lam):
        # written out element by element on purpose (independent of any vectorised solution)
        chain = (1.0 - beta) ** 0.5
        return mean + (lam * chain) * (var.expand_as(mean) * grad)

    def run(c):
        inputs = [x.clone() if isinstance(x, torch.Tensor) else x for x in c]
        out = _call(fn, *inputs)
        for before, after, name in zip(c[:3], inputs[:3], ("mean_g", "var_g", "grad_g")):
            if not torch.equal(before, after):
                raise _Raised(_fail(f"{name} was modified in place: build a new tensor instead "
                                    f"(the planner still reads its inputs afterwards)"))
        return out

    # the diagnostic case: nothing special, so each plausible slip gives a different answer
    main = case(2, (2, K, 4), 0.3, 1.7)
    mean, var, grad, beta, lam = main
    out = run(main)
    bad = _tensor_result(out, mean, "async_hl_guidance")
    if bad is not None:
        return bad
    if not _close(out, expected(*main)):
        slips = [
            (mean + lam * var * grad,
             "result differs when beta_t != 0: did you forget the sqrt(1 - beta_t) chain-rule factor "
             "d tau^g_t / d mu_theta_g of Eq. (11)?"),
            (mean + lam * var * (1 - beta) * grad,
             "you multiplied by (1 - beta_t); the chain-rule factor is its square root, sqrt(1 - beta_t)"),
            (mean + lam * var * math.sqrt(beta) * grad,
             "you used sqrt(beta_t); the chain-rule factor is sqrt(1 - beta_t) (the forward step "
             "q(tau^g_t | tau^g_{t-1}) has mean sqrt(1 - beta_t) tau^g_{t-1})"),
            (mean + lam * var * grad / math.sqrt(1 - beta),
             "you divided by sqrt(1 - beta_t); multiply by it (Eq. (11))"),
            (mean - lam * var * math.sqrt(1 - beta) * grad,
             "the sign is flipped: guidance moves the mean UP the gradient of log p_phi(O | .), add the term"),
            (mean + lam * math.sqrt(1 - beta) * grad,
             "the variance Sigma^g_t is missing: the step is lambda_g * Sigma^g_t * J^Asy (Eq. (10))"),
            (mean + lam * var.sqrt() * math.sqrt(1 - beta) * grad,
             "you scaled by sqrt(Sigma^g_t), the standard deviation; Eq. (10) uses the variance"),
            (mean + var * math.sqrt(1 - beta) * grad,
             "lambda_g is missing: the guidance term is scaled by lambda_g"),
            (lam * var * math.sqrt(1 - beta) * grad,
             "you returned the guidance shift only: add it to the mean mu_theta_g(tau^g_t, t)"),
            (mean + lam * var.mean() * math.sqrt(1 - beta) * grad,
             "Sigma^g_t must multiply elementwise (it can be a tensor the shape of the mean), not as its average"),
        ]
        for value, message in slips:
            if _close(out, value):
                return _fail(message)
        zero_beta = case(2, (2, K, 4), 0.0, 1.7)
        if _close(run(zero_beta), expected(*zero_beta)):
            return _fail("correct when beta_t = 0 but not when beta_t != 0: check the chain-rule "
                         "factor sqrt(1 - beta_t) of Eq. (11)")
        err = (out - expected(*main)).abs().max().item()
        return _fail(f"result differs from mean_g + lambda_g * var_g * sqrt(1 - beta_t) * grad_g "
                     f"(max abs error {err:.3g} at beta_t={beta}, lambda_g={lam})")

    # the remaining cases: broadcasting, other betas and lambdas, lambda_g = 0
    for c, label in [(case(3, (3, 1, 1), 0.02, 0.5), "a per-plan variance of shape [B, 1, 1]"),
                     (case(1, (1, K, 4), 0.9, 4.0), "beta_t = 0.9, lambda_g = 4"),
                     (case(1, (1, 1, 1), 0.0, 1.0), "beta_t = 0, lambda_g = 1"),
                     (case(2, (2, K, 4), 0.4, 0.0), "lambda_g = 0 (must return mean_g unchanged)")]:
        out = run(c)
        bad = _tensor_result(out, c[0], "async_hl_guidance")
        if bad is not None:
            return _fail(f"with {label}: {bad.message}")
        if not _close(out, expected(*c)):
            return _fail(f"wrong with {label} (max abs error {(out - expected(*c)).abs().max().item():.3g})")
    return _ok("async_hl_guidance matches Eqs. (10)–(11) on 5 random cases "
               "(elementwise and broadcast Sigma, beta_t in [0, 0.9], lambda_g in [0, 4]).")


# ============================================================================ exercise 2
def _small_segment_classifier(h: int, seed: int = 0):
    """A small randomly initialised segment classifier net(x [M, h, 6], t [M], cond [M, 8]) -> [M]."""
    from chdlite.nets import ValueNet

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = ValueNet(h, 6, dim=8, dim_mults=(1, 2), cond_dim=8)
        with torch.no_grad():          # a livelier head, so that every slip changes the output
            for p in net.head.parameters():
                p.mul_(4.0)
    return net.eval()


def _segment_reference(net, tau_g: Tensor, tau_x: Tensor, t: int, N: int) -> Tensor:
    """sum_i net(tau^x_{t,i}, t, (g_{t,i}, g_{t,i+1})), one segment at a time."""
    B = tau_g.shape[0]
    out = []
    for b in range(B):
        total = 0.0
        for i in range(N):
            pair = torch.cat([tau_g[b, i], tau_g[b, i + 1]])[None]
            total = total + net(tau_x[b * N + i][None], torch.tensor([t]), pair)[0]
        out.append(total)
    return torch.stack(out)


@_guarded
def check_segment_log_p(fn) -> CheckResult:
    """Check ``fn(net, tau_g, tau_x, t, n_segments) -> [B]``, the segment-wise coupled classifier
    of Eq. (13):

        log p_phi(O_{1:N} = 1 | tau^g_t, tau^x_t) = sum_{i=1}^N  net(tau^x_{t,i}, t, (g_{t,i}, g_{t,i+1}))

    with tau_g [B, K, 4], tau_x [B*N, h, 6] plan-major (row b*N + i is segment i of plan b),
    t an int, the raw network outputs summed (no reward scaling), and the result differentiable
    in tau_g and tau_x. Uses a small random ValueNet, B = 1 and B = 3, two levels t."""
    h, K = 8, 5
    N = K - 1
    net = _small_segment_classifier(h)
    g = torch.Generator().manual_seed(99)

    def inputs(B):
        return torch.randn(B, K, 4, generator=g), torch.randn(B * N, h, 6, generator=g)

    def run(tau_g, tau_x, t):
        a, b = tau_g.clone(), tau_x.clone()
        out = _call(fn, net, a, b, t, N, hint="net(x [M, h, 6], t [M] long, cond [M, 8]) -> [M]")
        if not (torch.equal(a, tau_g) and torch.equal(b, tau_x)):
            raise _Raised(_fail("tau_g or tau_x was modified in place"))
        return out

    with torch.no_grad():
        # --- one plan
        tau_g, tau_x = inputs(1)
        out = run(tau_g, tau_x, 3)
        ref = _segment_reference(net, tau_g, tau_x, 3, N)
        bad = _tensor_result(out, ref, "segment_log_p")
        if bad is not None:
            if isinstance(out, torch.Tensor) and out.numel() == N:
                return _fail(f"returned {out.numel()} values for one plan: these look like the N = {N} "
                             f"per-segment terms; sum them per plan (result shape [B])")
            return _fail(bad.message + " (one value per plan: [B])")
        if not _close(out, ref):
            return _diagnose_segment(out, ref, net, tau_g, tau_x, 3, N, h)

        # --- three plans: plan-major layout
        tau_g, tau_x = inputs(3)
        out = run(tau_g, tau_x, 5)
        ref = _segment_reference(net, tau_g, tau_x, 5, N)
        bad = _tensor_result(out, ref, "segment_log_p")
        if bad is not None:
            return _fail(f"with B = 3 plans: {bad.message}")
        if not _close(out, ref):
            return _diagnose_segment(out, ref, net, tau_g, tau_x, 5, N, h, several=True)

    # --- differentiable (guidance needs d log p / d tau^g and d log p / d tau^x)
    tau_g, tau_x = inputs(2)
    a, b = tau_g.clone().requires_grad_(True), tau_x.clone().requires_grad_(True)
    out = _call(fn, net, a, b, 2, N)
    if not isinstance(out, torch.Tensor) or not out.requires_grad:
        return _fail("the result is not differentiable (torch.no_grad, .detach(), .item() or numpy "
                     "inside?): the coupled guidance differentiates log p_phi with respect to tau^g and tau^x")
    dg, dx = torch.autograd.grad(out.sum(), (a, b), allow_unused=True)
    a2, b2 = tau_g.clone().requires_grad_(True), tau_x.clone().requires_grad_(True)
    rg, rx = torch.autograd.grad(_segment_reference(net, a2, b2, 2, N).sum(), (a2, b2))
    if dg is None or not _close(dg, rg, 1e-4):
        return _fail("the gradient with respect to tau_g is wrong: the subgoal pairs must be built "
                     "from tau_g itself (torch.cat of g_i and g_{i+1}), so that the LL -> HL feedback exists")
    if dx is None or not _close(dx, rx, 1e-4):
        return _fail("the gradient with respect to tau_x is wrong")
    return _ok("segment_log_p matches sum_i net(tau^x_i, t, (g_i, g_{i+1})) of Eq. (13) "
               "for B = 1 and B = 3 plans, and its gradients in tau^g and tau^x are right.")


def _diagnose_segment(out, ref, net, tau_g, tau_x, t, N, h, several=False) -> CheckResult:
    B = tau_g.shape[0]
    tt = torch.full((B * N,), t, dtype=torch.long)

    def cond(first, second):
        return torch.cat([first, second], dim=-1).reshape(-1, 8)

    good_pairs = cond(tau_g[:, :-1], tau_g[:, 1:])
    per_seg = net(tau_x, tt, good_pairs)
    slips = [
        (per_seg.reshape(B, N).mean(1),
         "you averaged over the segments: Eq. (13) is a PRODUCT of the segment "
         "probabilities p_phi(O_i | g_i, tau^x_i), so log p(O_{1:N}) is a SUM over segments i"),
        ((h - 1) * per_seg.reshape(B, N).sum(1),
         "you multiplied by h - 1 (the library's reward unit, 1 / reward_scale); this exercise asks "
         "for the raw sum of the network outputs"),
        (net(tau_x, tt, cond(tau_g[:, 1:], tau_g[:, :-1])).reshape(B, N).sum(1),
         "the pair is in the wrong order: segment i's cond vector is (g_i, g_{i+1}), its start subgoal first"),
        (net(tau_x, tt, cond(tau_g[:, :-1], tau_g[:, :-1])).reshape(B, N).sum(1),
         "segment i's cond must be the pair (g_i, g_{i+1}) of its two end subgoals, not g_i twice"),
        (net(tau_x, torch.zeros_like(tt), good_pairs).reshape(B, N).sum(1),
         "the classifier level t was not passed (or passed as 0): give the net torch.full((B*N,), t)"),
        (net(tau_x, tt - 1, good_pairs).reshape(B, N).sum(1),
         "the net got level t - 1; the classifier scores (tau^g_t, tau^x_t) at level t"),
        (net(tau_x, tt, good_pairs).reshape(N, B).sum(0),
         "the segments are summed across the wrong axis: tau_x is plan-major (row b*N + i is segment i "
         "of plan b), so reshape the outputs to [B, N] and sum over N"),
        (per_seg.reshape(B, N)[:, 1:].sum(1) if N > 1 else per_seg * 0,
         "the first segment is missing from the sum (i runs over all N segments)"),
        (per_seg.reshape(B, N)[:, :-1].sum(1) if N > 1 else per_seg * 0,
         "the last segment is missing from the sum (i runs over all N segments)"),
    ]
    if B > 1:
        other = per_seg.reshape(B, N)
        slips.append((other.sum().expand(B),
                      "every plan got the total over ALL plans: sum over the segments of each plan separately"))
    for value, message in slips:
        if value.shape == out.shape and _close(out, value):
            return _fail(message)
    ratio = out.double() / ref.double()
    if bool((ref.abs() > 1e-3).all()) and torch.allclose(ratio, ratio.mean().expand_as(ratio), rtol=1e-4, atol=1e-6):
        return _fail(f"your result is {ratio.mean().item():.4g} times the sum over the segments: drop the constant "
                     f"factor (this exercise returns the raw sum; the planner applies the reward scale h - 1)")
    where = "with B = 3 plans (but right for one plan: check the plan-major layout)" if several else "for one plan"
    err = (out - ref).abs().max().item()
    return _fail(f"result differs from sum_i net(tau^x_i, t, (g_i, g_{{i+1}})) {where}; max abs error {err:.3g}")


# ============================================================================ exercise 3
def _as_steps(rounds, T):
    """Normalise a schedule to a list of lists of (level, t); raise ValueError on bad structure."""
    if isinstance(rounds, (str, bytes)) or not isinstance(rounds, (list, tuple)):
        raise ValueError(f"a schedule is a list of rounds, got {type(rounds).__name__}")
    if rounds and all(isinstance(r, (list, tuple)) and len(r) == 2 and isinstance(r[0], str) for r in rounds):
        raise ValueError(f"a schedule is a list of ROUNDS, each a list of steps, e.g. [[('hl', {T})], "
                         f"[('hl', {T - 1}), ('ll', {T})], ...]; got a flat list of steps")
    out = []
    for k, r in enumerate(rounds, 1):
        if isinstance(r, (str, bytes)) or not isinstance(r, (list, tuple, set, frozenset)):
            raise ValueError(f"round {k} must be a list of steps, got {r!r}")
        steps = []
        for s in r:
            if isinstance(s, (str, bytes)) or not isinstance(s, (list, tuple)) or len(s) != 2:
                raise ValueError(f"round {k}: a step is a pair (level, t) like ('hl', {T}), got {s!r}")
            level, t = s
            if level not in ("hl", "ll"):
                raise ValueError(f"round {k}: unknown level {level!r} in {s!r}; use 'hl' or 'll'")
            if isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, np.integer)):
                raise ValueError(f"round {k}: the step index of {s!r} must be an int")
            steps.append((level, int(t)))
        out.append(steps)
    return out


def schedule_problems(rounds, T: int) -> List[str]:
    """Everything wrong with a CHD sampling schedule for T diffusion steps, [] if it is valid.

    A schedule is a list of rounds; a round is a list of steps ``("hl", t)`` / ``("ll", t)``, the
    reverse step t -> t-1 of that level (t = T..1). The rules (Eq. (12) and Algorithm 2):

    * every step of both levels exactly once, no empty round;
    * at most one step of each level per round (one network call per level and round);
    * HL step t-1 after HL step t (it denoises tau^g_{t-1}, HL step t's output);
    * LL step t after HL step t: p_theta_x(tau^x_{t-1} | tau^g_{t-1}, tau^x_t) reads tau^g_{t-1};
    * LL step t after LL step t+1 (it denoises tau^x_t, LL step t+1's output).

    "After" means in a strictly later round. This does not check that the schedule is the shortest
    possible (:func:`check_async_schedule` does)."""
    try:
        sched = _as_steps(rounds, T)
    except ValueError as e:
        return [str(e)]
    problems = []
    where = {}
    for k, r in enumerate(sched, 1):
        if not r:
            problems.append(f"round {k} is empty: drop it (an empty round still costs a sequential wait)")
        for level in ("hl", "ll"):
            mine = [s for s in r if s[0] == level]
            if len(mine) > 1:
                problems.append(f"round {k} holds {len(mine)} {level.upper()} steps {mine}: one {level.upper()} "
                                f"call per round, and each {level.upper()} step needs the previous one's output")
        for s in r:
            where.setdefault(s, []).append(k)
    for s in sorted(where):
        if not 1 <= s[1] <= T:
            problems.append(f"{s} is not a step: t runs from T = {T} down to 1 (step t denoises level t -> t-1)")
    for level in ("hl", "ll"):
        for t in range(T, 0, -1):
            ks = where.get((level, t), [])
            if not ks:
                problems.append(f"{(level, t)} is missing: every step of both levels runs exactly once")
            elif len(ks) > 1:
                problems.append(f"{(level, t)} appears {len(ks)} times (rounds {ks}): every step runs exactly once")
    if problems:
        return problems
    r = {s: ks[0] for s, ks in where.items()}
    for t in range(T, 1, -1):
        if r[("hl", t - 1)] <= r[("hl", t)]:
            problems.append(f"('hl', {t - 1}) in round {r[('hl', t - 1)]} must come after ('hl', {t}) in round "
                            f"{r[('hl', t)]}: HL step {t - 1} denoises tau^g_{t - 1}, the output of HL step {t}")
    for t in range(T, 0, -1):
        if r[("ll", t)] <= r[("hl", t)]:
            problems.append(f"('ll', {t}) in round {r[('ll', t)]} must come after ('hl', {t}) in round "
                            f"{r[('hl', t)]}: the LL step {t} -> {t - 1} is conditioned on tau^g_{t - 1}, "
                            f"which HL step {t} produces")
        if t < T and r[("ll", t)] <= r[("ll", t + 1)]:
            problems.append(f"('ll', {t}) in round {r[('ll', t)]} must come after ('ll', {t + 1}) in round "
                            f"{r[('ll', t + 1)]}: LL step {t} denoises tau^x_{t}, the output of LL step {t + 1}")
    return problems


@_guarded
def check_async_schedule(fn) -> CheckResult:
    """Check ``fn(T) -> list of rounds``, the asynchronous schedule of Algorithm 2 / Eq. (9): valid
    by its dependencies (:func:`schedule_problems`) and using the minimal T + 1 sequential
    rounds, for T in (1, 2, 3, 5, 32)."""
    for T in (3, 1, 2, 5, 32):
        rounds = _call(fn, T)
        problems = schedule_problems(rounds, T)
        shown = f"\n  your schedule for T = {T}: {rounds!r}" if T <= 5 else ""
        if problems:
            head = f"for T = {T}: " + problems[0]
            more = f"\n  (+ {len(problems) - 1} more problem(s): {problems[1:3]})" if len(problems) > 1 else ""
            return _fail(head + more + shown)
        n = len(rounds)
        if n != T + 1:
            msg = (f"for T = {T} the schedule is valid but takes {n} sequential rounds; the minimum is "
                   f"T + 1 = {T + 1} (the chain ('hl', {T}), ..., ('hl', 1), ('ll', 1) needs that many)")
            if n == 2 * T:
                msg += (". This looks like the synchronous chain (HL step, then LL step, in turn): "
                        "let LL step t+1 run in the same round as HL step t")
            return _fail(msg + shown)
    return _ok("async_schedule respects every dependency of Eq. (9) and takes the minimal "
               "T + 1 rounds (T = 1, 2, 3, 5, 32).")


# ============================================================================ exercise 4
UMAZE = "chdlite/PymunkMaze-UMaze-v0"


class FakeSweepPlanner:
    """A duck-typed stand-in for a CHD planner, for checking a lambda sweep in a second.

    * ``with_options(**kw)`` returns a copy with the given sampling fields (it remembers
      ``lambda_g``); unknown fields raise TypeError, as :meth:`HierPlanner.with_options` does.
    * ``plan(obs, goal_xy, seed)`` returns a valid :class:`chdlite.Plan`: a straight line of
      ``horizon`` states from ``obs`` to the goal, ``info = {"lambda_g": ..., "seed": ...}``.

    All copies share ``calls``, a list of ``(lambda_g, seed)`` for every plan made."""

    def __init__(self, lambda_g: float = 1.0, horizon: int = 40, calls: Optional[list] = None):
        self.lambda_g = lambda_g
        self.horizon = horizon
        self.calls = [] if calls is None else calls

    def with_options(self, *, progress: bool = False, **kw) -> "FakeSweepPlanner":
        from chdlite.hier_configs import HierConfig

        bad = set(kw) - set(HierConfig.SAMPLING_FIELDS)
        if bad:
            raise TypeError(f"with_options changes sampling fields only, not {sorted(bad)}")
        return FakeSweepPlanner(kw.get("lambda_g", self.lambda_g), self.horizon, self.calls)

    def plan(self, obs, goal_xy, seed: int = 0):
        from chdlite.planners.base import Plan, check_plan_inputs

        obs, goal_xy = check_plan_inputs(obs, goal_xy)
        goal = np.array([goal_xy[0], goal_xy[1], 0.0, 0.0])
        states = np.linspace(obs, goal, self.horizon)
        self.calls.append((self.lambda_g, int(seed)))
        return Plan(states=states, actions=np.zeros((self.horizon, 2)),
                    info={"lambda_g": self.lambda_g, "seed": int(seed)})


@_guarded
def check_lambda_sweep(fn) -> CheckResult:
    """Check ``fn(planner, lambdas, env_id, episodes, seed) -> {float(lambda): Scores}`` on a
    :class:`FakeSweepPlanner`: one Scores per lambda^g (Eq. (10)'s guidance scale),
    each made by ``planner.with_options(lambda_g=lam)``, all on the SAME seeded episodes
    (paired), with the requested env, episode count and ``reference=False``."""
    from chdlite.evaluation import Scores

    base_lambda, lambdas, episodes, seed = 1.0, [0.0, 0.5, 2.0], 3, 11
    planner = FakeSweepPlanner(lambda_g=base_lambda)
    out = _call(fn, planner, list(lambdas), UMAZE, episodes, seed)
    if not isinstance(out, dict):
        return _fail(f"lambda_sweep must return a dict {{lambda: Scores}}, got {type(out).__name__}")
    try:
        keys = {float(k): v for k, v in out.items()}
    except (TypeError, ValueError):
        return _fail(f"the dict's keys must be the lambdas (floats), got {list(out)}")
    want = [float(x) for x in lambdas]
    missing, extra = [x for x in want if x not in keys], [k for k in keys if k not in want]
    if missing or extra:
        return _fail(f"the dict's keys must be exactly the lambdas {want}; missing {missing}, unexpected {extra}")
    if planner.lambda_g != base_lambda:
        return _fail("the sweep changed the planner it was given (planner.lambda_g); use "
                     "planner.with_options(lambda_g=lam), which returns a new planner")
    expected_seeds = list(range(seed, seed + episodes))
    first = None
    for lam in want:
        s = keys[lam]
        if not isinstance(s, Scores):
            return _fail(f"lambda_g={lam}: expected a chdlite.evaluation.Scores (what chdlite.evaluate "
                         f"returns), got {type(s).__name__}")
        if s.env_id != UMAZE:
            return _fail(f"lambda_g={lam} was evaluated on {s.env_id!r}, not the env_id passed in ({UMAZE!r})")
        if len(s.returns) != episodes:
            return _fail(f"lambda_g={lam} has {len(s.returns)} episodes; {episodes} were asked for")
        used = sorted({(ep.plan.info.get("lambda_g") if ep.plan is not None else None) for ep in s.episodes},
                      key=repr)
        if used != [lam]:
            hint = (" (the planner's own setting: did you evaluate `planner` instead of "
                    "planner.with_options(lambda_g=lam)?)" if used == [base_lambda] else "")
            return _fail(f"the Scores under key {lam} were made by a planner with lambda_g = "
                         f"{used[0] if len(used) == 1 else used}{hint}")
        seeds = [ep.seed for ep in s.episodes]
        if seeds != expected_seeds:
            return _fail(f"lambda_g={lam} was evaluated on episode seeds {seeds}, not {expected_seeds}: use the "
                         f"seed passed in ({seed}) for EVERY lambda, so that all lambdas see the same starts, "
                         f"goals and noise (a paired comparison)")
        if first is None:
            first = s
        elif not (np.array_equal(s.start_cells, first.start_cells)
                  and np.array_equal(s.goal_cells, first.goal_cells)):
            return _fail(f"lambda_g={lam} saw other start / goal cells than lambda_g={want[0]}: the episodes "
                         f"must be the same for every lambda (paired)")
        if s.ref_random is not None:
            return _fail("pass reference=False to chdlite.evaluate: the random / expert reference "
                         "returns are not needed for a sweep and cost two extra rollouts per episode")
    plan_seeds = sorted(sd for _, sd in planner.calls)
    if plan_seeds != sorted(expected_seeds * len(want)):
        return _fail(f"the planner was asked for {len(planner.calls)} plans; a sweep of {len(want)} lambdas x "
                     f"{episodes} episodes makes {len(want) * episodes}")
    return _ok(f"lambda_sweep evaluates each of {len(want)} lambdas with planner.with_options(lambda_g=lam) "
               f"on the same {episodes} seeded episodes (paired).")
