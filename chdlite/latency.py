"""Plan latency of Diffuser, BHD and CHD with the same number of diffusion steps T (Table 3).

Used by ``benchmarks/plan_latency.py`` (the command line) and chapter 6. All three planners use
the same LL/flat network (a TemporalUnet of the hierarchical config's ``ll_dim`` x
``ll_dim_mults``); the flat Diffuser plans the whole L = (K-1)(h-1)+1 steps in one piece. Each
latency is the median over plans, the planners interleaved so that a change in the machine's
load hits all alike. Latency does not depend on the weights, so untrained networks are the
default (nothing is trained); ``trained=True`` uses the cached models.

Why the CHD/BHD ratio depends on the two networks' costs: an async round runs one HL call and
one LL call at the same time, so it costs about max(c_HL, c_LL), against c_HL + c_LL for a BHD
step pair. With T steps the floor of CHD/BHD is (T+1) max(c_HL, c_LL) / (T (c_HL + c_LL)),
0.516 at T = 32 only when the two costs are equal. :func:`balanced_hl_dim` finds the HL width
whose call costs as much as the LL call, the situation of the paper's GPU, where both small
U-Nets are bound by kernel launches rather than arithmetic.

On a GPU (``device="cuda"``) a call returns once its kernels are queued, not when they have
run, so every timed call here ends with :func:`synchronize`; otherwise each call would look
nearly free and the ratios would measure the launch queue.
"""
from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np
import torch

import chdlite
from chdlite import windows as windows_lib
from chdlite.envs.maps import get_layout
from chdlite.guidance import in_guidance_window
from chdlite.classifiers import build_classifier
from chdlite.concurrency import Concurrent, trace_network
from chdlite.domain import PAIR_DIM
from chdlite.planners import bhd, chd, diffuser
from chdlite.planners.hierarchy import build_hl, build_ll, levels


def start_goal(maze: str):
    """D4RL's fixed goal cell and the free cell farthest from it, as (obs [4], goal_xy [2])."""
    layout = get_layout(maze)
    goal = layout.cell_to_xy(layout.goal_cell)
    far = max(layout.free_cells, key=lambda c: float(np.linalg.norm(layout.cell_to_xy(c) - goal)))
    return np.array([*layout.cell_to_xy(far), 0.0, 0.0]), np.asarray(goal, dtype=np.float64)


def _normalizer():
    # a plausible maze range: untrained planners only need some scaling to plan
    return windows_lib.Normalizer(mins=[-6.0, -5.0, -5.0, -5.0, -1.0, -1.0], maxs=[6.0, 5.0, 5.0, 5.0, 1.0, 1.0])


def untrained(cfg_flat, cfg_bhd, cfg_chd):
    torch.manual_seed(0)
    norm = _normalizer()
    net, diff = diffuser.build(cfg_flat)
    flat = diffuser.DiffuserPlanner(cfg_flat, net, diff, norm)
    planners = {"flat": flat}
    for kind, cfg, mod, cls in (("bhd", cfg_bhd, bhd, bhd.BHDPlanner), ("chd", cfg_chd, chd, chd.CHDPlanner)):
        hl, ll, _ = mod.build(cfg)
        classifiers = {m: build_classifier(cfg, m).eval() for m in ("hl", "segment", "trajectory")}
        planners[kind] = cls(cfg, hl, ll, norm, classifiers)
    return planners


def trained(cfg_flat, cfg_bhd, cfg_chd):
    return {"flat": chdlite.train(cfg_flat), "bhd": chdlite.train(cfg_bhd), "chd": chdlite.train(cfg_chd)}


def synchronize(device) -> None:
    """Wait until every kernel queued on ``device`` has run (a no-op on the CPU)."""
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def check_device(device) -> torch.device:
    """``device`` as a torch.device, refused with a ValueError where this machine lacks it."""
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device must be 'cpu' or 'cuda[:n]', got {device!r} ({e})") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(device)!r} asked for, but torch {torch.__version__} sees no CUDA device here")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda[:n]', got {str(device)!r}")
    return device


def time_rows(rows, obs, goal, n: int, warmup: int, between=None, per_turn: dict = None, device="cpu"):
    """Median plan latency of every row, the rows interleaved (one plan of each in turn) so that
    a change in the machine's load hits all planners alike; ``between()``, if given, runs after
    each turn (:func:`measure` times the single network calls there, in the same window);
    ``per_turn`` ({}), if given, receives every row's seconds turn by turn ({key: [s] * n});
    ``device``: where the planners run (each timing waits for its kernels: :func:`synchronize`).
    Returns {key: (seconds, info)}."""
    for _, planner, _ in rows:
        for s in range(warmup):
            planner.plan(obs, goal, seed=s)
    ts = {key: [] for _, _, key in rows}
    if per_turn is not None:
        per_turn.update(ts)                     # the same lists, filled below
    info = {}
    for i in range(n):
        for _, planner, key in rows:
            synchronize(device)
            t0 = time.perf_counter()
            p = planner.plan(obs, goal, seed=100 + i)
            synchronize(device)
            ts[key].append(time.perf_counter() - t0)
            info[key] = p.info
        if between is not None:
            between()
    return {key: (statistics.median(v), info[key]) for key, v in ts.items()}


def time_calls(calls: dict, n: int, samples: dict = None, device="cpu") -> dict:
    """Time every callable of ``calls`` ({name: fn}) ``n`` times, interleaved (one call of each
    in turn), appending the seconds to ``samples`` ({name: list}, created if None); returns it.
    Interleaving matters on a shared machine, whose speed drifts from one second to the next:
    timed one after the other, two costs could come from different machines. ``device``: where
    the calls run (each timing waits for its kernels: :func:`synchronize`)."""
    samples = {k: [] for k in calls} if samples is None else samples
    for _ in range(n):
        for k, fn in calls.items():
            synchronize(device)
            t0 = time.perf_counter()
            fn()
            synchronize(device)
            samples[k].append(time.perf_counter() - t0)
    return samples


def component_calls(planner_chd, planner_bhd) -> dict:
    """{name: fn} for one HL call, one LL call (all N segments), one coupled classifier gradient
    and one HL-classifier gradient, as the planners make them, and the HL and LL calls run at
    once the way an async round runs them (``"HL + LL at once"``: a
    :class:`~chdlite.concurrency.Concurrent` of the config's mode and intra-op threads, in its
    session), and that round with nothing to run (``"round hand-over (no calls)"``: what passing
    work to the worker thread and back costs by itself). On a machine where two calls slow each other down (cores shared with other work,
    one memory system) the last costs more than the slower call alone."""
    c = planner_chd.cfg
    dev = planner_chd.device
    tau_g = torch.randn(1, c.n_subgoals, 4, device=dev)
    tau_x = torch.randn(c.n_segments, c.h, 6, device=dev)
    s0, sg = tau_g[:, 0], tau_g[:, -1]
    ctx = planner_chd.context(s0, sg)
    hl, ll, llb = planner_chd.hl_net(), planner_chd.ll_net(), planner_bhd.ll_net()
    t1, tN = levels(5, 1, dev), levels(5, c.n_segments, dev)
    hl_cls = planner_bhd.classifiers["hl"]
    pair = Concurrent("threads", dev, c.intra_op_threads)

    def hl_grad():
        with torch.enable_grad():
            x = tau_g.clone().requires_grad_(True)
            torch.autograd.grad(hl_cls(x, t1).sum(), x)

    def together():
        with pair.session():
            pair(lambda: hl(tau_g, t1), lambda: ll(tau_x, tN, *planner_chd.ll_cond(tau_g)))

    def hand_over():
        with pair.session():
            pair(lambda: None, lambda: None)

    def no_grad(fn):
        def run():
            with torch.no_grad():
                return fn()
        return run

    return {"HL call": no_grad(lambda: hl(tau_g, t1)),
            "LL call (CHD)": no_grad(lambda: ll(tau_x, tN, *planner_chd.ll_cond(tau_g))),
            "LL call (BHD)": no_grad(lambda: llb(tau_x, tN, *planner_bhd.ll_cond(tau_g))),
            "segment classifier grad": no_grad(lambda: planner_chd.coupled_gradients(tau_g, tau_x, 5, ctx)),
            "HL classifier grad": hl_grad,
            "HL + LL at once": no_grad(together),
            "round hand-over (no calls)": no_grad(hand_over)}


def _median_call(fn, n=50, device="cpu"):
    """Median seconds of ``fn()`` over n calls, after 5 warm-up calls."""
    time_calls({"fn": fn}, 5, device=device)                                # warm-up
    return statistics.median(time_calls({"fn": fn}, n, device=device)["fn"])


def component_costs(planner_chd, planner_bhd, n: int = 50) -> dict:
    """Median seconds of each call of :func:`component_calls`, timed interleaved (:func:`time_calls`)."""
    calls, dev = component_calls(planner_chd, planner_bhd), planner_chd.device
    time_calls(calls, 5, device=dev)                                        # warm-up
    return {k: statistics.median(v) for k, v in time_calls(calls, n, device=dev).items()}


def hl_call_cost(cfg, n: int = 50, device="cpu") -> float:
    """Median seconds of one traced HL call of an (untrained) HL network of ``cfg``, [1, K, 4]."""
    net = build_hl(cfg).eval().to(device)
    x, t = torch.zeros(1, cfg.n_subgoals, 4, device=device), torch.ones(1, dtype=torch.long, device=device)
    traced = trace_network(net, x, t)
    with torch.no_grad():
        return _median_call(lambda: traced(x, t), n, device)


def ll_call_cost(cfg, n: int = 50, device="cpu") -> float:
    """Median seconds of one traced LL call over all N segments, [N, h, 6] (+ the [N, 8] cond)."""
    net = build_ll(cfg).eval().to(device)
    ex = [torch.zeros(cfg.n_segments, cfg.h, 6, device=device),
          torch.ones(cfg.n_segments, dtype=torch.long, device=device)]
    if cfg.ll_cond_vector:
        ex.append(torch.zeros(cfg.n_segments, PAIR_DIM, device=device))
    traced = trace_network(net, *ex)
    with torch.no_grad():
        return _median_call(lambda: traced(*ex), n, device)


def balanced_hl_dim(cfg, dims=tuple(range(32, 161, 8)), mults=(1, 2, 4), device="cpu"):
    """The HL width (with ``mults``) whose call cost is closest to the LL call's on ``device``;
    returns (dim, {dim: HL seconds}, LL seconds). Stops early once a width costs more than the LL.
    The default widths step by 8 (GroupNorm's 8 groups divide each): on a fast host the LL call
    costs as much as a narrow HL, and a coarser grid there leaves the HL far from it."""
    ll_c = ll_call_cost(cfg, device=device)
    costs = {}
    for d in dims:
        costs[d] = hl_call_cost(dataclasses.replace(cfg, hl_dim=d, hl_dim_mults=tuple(mults)), device=device)
        if costs[d] >= ll_c:
            break
    best = min(costs, key=lambda d: abs(costs[d] - ll_c))
    return best, costs, ll_c


def ideal_seconds(cfg, costs: dict, guided: bool, contended: bool = False) -> dict:
    """The critical path of one plan, from the cost of one call of each network: {"bhd", "chd"}.

    BHD runs T HL steps (each guided one adds ``n_guide_steps`` HL-classifier gradients) and then
    T LL steps. CHD-async runs round 1 (one HL call), T-1 rounds in which the HL call overlaps
    the LL call followed by the coupled classifier's gradients (those need only the round's input
    and the LL's output, so a guided round costs max(c_HL, c_LL + n c_cls)), and a last LL round
    (plus its gradients where level 0 is guided). Everything else a plan does (noise,
    inpainting, Python, and two calls slowing each other down when they share the cores) is
    left out, so a measured latency lies above its ideal: :func:`overheads` says by how much.

    ``contended``: a round's two calls cost what they were measured to cost together
    (``costs["HL + LL at once"]``) instead of max(c_HL, c_LL), the classifier's gradients
    added after them; the floor this machine's cores allow rather than the ideal overlap."""
    T, n = cfg.n_diffusion_steps, cfg.n_guide_steps
    c_g, c_x = costs["HL call"], costs["LL call (CHD)"]
    c_xb = costs.get("LL call (BHD)", c_x)
    c_cls, c_hl_cls = costs["segment classifier grad"], costs["HL classifier grad"]
    window = lambda t: guided and n > 0 and bool(in_guidance_window(t, cfg.t_stopgrad, cfg.t_max))
    bhd = sum(c_g + (n * c_hl_cls if window(t) and cfg.lambda_g else 0.0) for t in range(T, 0, -1)) + T * c_xb
    if contended:
        c_pair = costs["HL + LL at once"]
        overlapped = lambda t: c_pair + (n * c_cls if window(t) else 0.0)
    else:
        overlapped = lambda t: max(c_g, c_x + (n * c_cls if window(t) else 0.0))
    chd = c_g + sum(overlapped(t) for t in range(T - 1, 0, -1))
    chd += c_x + (n * c_cls if window(0) and cfg.lambda_x else 0.0)
    return {"bhd": bhd, "chd": chd}


def configs_for(maze: str, T: int = 32, budget=None, **hier_overrides):
    """(flat, bhd, chd) configs with the same T; the flat net is the hierarchical LL's net over L."""
    cfg_bhd = chdlite.configs.get(f"bhd-{maze}", budget, n_diffusion_steps=T, **hier_overrides)
    cfg_chd = chdlite.configs.get(f"chd-{maze}", budget, n_diffusion_steps=T, **hier_overrides)
    cfg_flat = chdlite.configs.get(f"diffuser-{maze}", budget, n_diffusion_steps=T, horizon=cfg_chd.plan_length,
                                   dim=cfg_chd.ll_dim, dim_mults=cfg_chd.ll_dim_mults)
    return cfg_flat, cfg_bhd, cfg_chd


ROWS = (("Diffuser (flat)", "flat", {}),
        ("BHD, HL classifier", "bhd", {"classifier": "hl"}),
        ("BHD, no classifier", "bhd0", {"classifier": "none"}),
        ("CHD async threads", "chd", {"classifier": "segment", "parallel": "threads"}),
        ("CHD async serial", "chd_serial", {"classifier": "segment", "parallel": "serial"}),
        ("CHD sync", "chd_sync", {"classifier": "segment", "schedule_mode": "sync"}),
        ("CHD async threads, no classifier", "chd0", {"classifier": "none", "parallel": "threads"}),
        ("CHD async serial, no classifier", "chd0_serial", {"classifier": "none", "parallel": "serial"}))


def measure(maze: str = "umaze", T: int = 32, plans: int = 20, warmup: int = 3, use_trained: bool = False,
            budget=None, trace: bool = True, keys=None, device="cpu", **hier_overrides) -> dict:
    """Time the rows of :data:`ROWS` (all, or those whose key is in ``keys``; the component costs
    need "bhd" and "chd") on one far start of ``maze``, the planners on ``device`` (on CUDA a
    threaded CHD round launches its two calls on two streams: :class:`Concurrent`); returns a dict with
    ``rows`` [(name, key, seconds, rounds, classifier_calls)], ``seconds`` {key: s},
    ``costs`` (one call of each network), ``floor`` (the ideal-overlap CHD/BHD ratio of two
    equal-length chains, (T+1) max(c_HL, c_LL) / (T (c_HL + c_LL))), ``floors`` (the exact
    ideal ratios, unguided and guided, of :func:`floors`), ``overheads`` (each planner's
    measured seconds above its own ideal, :func:`overheads`), ``paired`` (:func:`paired_floors`)
    and ``turns``, the raw timings behind it: ``{"seconds": {key: [s] * plans}, "costs":
    [{call: s}] * plans}``, each turn's calls the median of the 5 timed right after it."""
    if plans < 1:
        raise ValueError(f"plans must be >= 1, got {plans}")
    device = check_device(device)
    cfg_flat, cfg_bhd, cfg_chd = configs_for(maze, T, budget, **hier_overrides)
    if not trace:
        cfg_bhd, cfg_chd = (dataclasses.replace(c, trace=False) for c in (cfg_bhd, cfg_chd))
    p = trained(cfg_flat, cfg_bhd, cfg_chd) if use_trained else untrained(cfg_flat, cfg_bhd, cfg_chd)
    p = {k: planner.to(device) for k, planner in p.items()}   # before tracing: a trace is fixed to its device
    if trace:
        # the flat planner gets the same execution engine as the hierarchical ones
        ex = [torch.zeros(1, cfg_flat.horizon, 6, device=device), torch.ones(1, dtype=torch.long, device=device)]
        if cfg_flat.endpoint_cond:
            ex.append(torch.zeros(1, PAIR_DIM, device=device))
        p["flat"].net = trace_network(p["flat"].net, *ex)
    known = [key for _, key, _ in ROWS]
    keys = known if keys is None else list(keys)
    bad = sorted(set(keys) - set(known))
    if bad or not {"bhd", "chd"} <= set(keys):
        raise ValueError(f"keys must be among {known} and include 'bhd' and 'chd'; got {list(keys)}")
    rows = []
    for name, key, opts in ROWS:
        if key not in keys:
            continue
        planner = p["flat"] if key == "flat" else p["bhd" if key.startswith("bhd") else "chd"].with_options(**opts)
        rows.append((name, planner, key))
    obs, goal = start_goal(maze)
    by_key = {key: planner for _, planner, key in rows}
    # the single calls are timed between the turns of plans, so both come from the same window
    calls = component_calls(by_key["chd"], by_key["bhd"])
    time_calls(calls, 5, device=device)                                     # warm-up
    turn_costs, turn_seconds = [], {}           # turn i's calls are the 5 timed right after its plans
    timed = time_rows(rows, obs, goal, plans, warmup, per_turn=turn_seconds, device=device,
                      between=lambda: turn_costs.append(time_calls(calls, 5, device=device)))
    seconds = {key: sec for key, (sec, _) in timed.items()}
    costs = {k: statistics.median(x for turn in turn_costs for x in turn[k]) for k in calls}
    hl_c, ll_c = costs["HL call"], costs["LL call (CHD)"]
    per_turn_costs = [{k: statistics.median(v) for k, v in turn.items()} for turn in turn_costs]
    return {"maze": maze, "T": T, "plans": plans, "configs": {"flat": cfg_flat, "bhd": cfg_bhd, "chd": cfg_chd},
            "rows": [(name, key, timed[key][0], timed[key][1].get("rounds", T), timed[key][1].get("classifier_calls", 0))
                     for name, _, key in rows],
            "seconds": seconds, "costs": costs,
            "floor": (T + 1) * max(hl_c, ll_c) / (T * (hl_c + ll_c)), "threads": torch.get_num_threads(),
            "device": str(device),
            "floors": floors(cfg_chd, costs),
            "overheads": overheads(cfg_chd, costs, seconds),
            "paired": paired_floors(cfg_chd, turn_seconds, per_turn_costs),
            "turns": {"seconds": turn_seconds, "costs": per_turn_costs}}


def floors(cfg_chd, costs: dict) -> dict:
    """The ideal-overlap CHD/BHD ratios of :func:`ideal_seconds`: {"unguided", "guided"}; the
    guided one compares CHD's segment classifier with BHD's HL classifier at the config's
    guidance settings. Where ``costs`` holds the two calls' cost at once, also
    "unguided, contended" and "guided, contended" (``ideal_seconds(..., contended=True)``)."""
    out = {}
    for name, guided in (("unguided", False), ("guided", True)):
        ideal = ideal_seconds(cfg_chd, costs, guided)
        out[name] = ideal["chd"] / ideal["bhd"]
        if "HL + LL at once" in costs:
            ideal = ideal_seconds(cfg_chd, costs, guided, contended=True)
            out[f"{name}, contended"] = ideal["chd"] / ideal["bhd"]
    return out


def paired_floors(cfg_chd, turn_seconds: dict, turn_costs: list) -> dict:
    """The measured CHD/BHD ratio against its floors, turn by turn: a turn's ratio is its CHD plan
    over its BHD plan, and its floors come from the calls timed right after that turn, so a drift
    of the machine's speed between turns moves both alike. ``turn_seconds`` {key: [s] * n},
    ``turn_costs`` [{call: s}] * n. Returns {label: {"measured", "floor", "measured - floor"}},
    each a :func:`_mean_se` over the n turns, for labels "unguided" and "guided" and, where the
    costs hold the two calls at once, their "..., contended" floors (:func:`floors`)."""
    out = {}
    for label, (a, b) in (("unguided", ("chd0", "bhd0")), ("guided", ("chd", "bhd"))):
        if not {a, b} <= set(turn_seconds):
            continue
        ratio = np.asarray(turn_seconds[a]) / np.asarray(turn_seconds[b])
        for name in (label, f"{label}, contended"):
            if name.endswith("contended") and "HL + LL at once" not in turn_costs[0]:
                continue
            floor = np.array([floors(cfg_chd, c)[name] for c in turn_costs])
            out[name] = {"measured": _mean_se(ratio), "floor": _mean_se(floor), "measured - floor": _mean_se(ratio - floor)}
    return out


def _mean_se(x) -> dict:
    """{"mean", "se", "median", "n"} of the samples x (se 0 for a single sample). The median is
    there because a turn on which the shared host stalls one plan moves the mean of the turns'
    ratios far more than their median."""
    x = np.asarray(x, dtype=np.float64)
    return {"mean": float(x.mean()), "se": float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0,
            "median": float(np.median(x)), "n": int(x.size)}


def overheads(cfg_chd, costs: dict, seconds: dict) -> dict:
    """Seconds each planner's measured plan spends above its own ideal critical path
    (:func:`ideal_seconds`), unguided (keys ``chd0``, ``bhd0``) and guided (``chd``, ``bhd``):
    {"unguided": {"chd": s, "bhd": s}, "guided": {...}}. The measured CHD/BHD ratio sits above
    its floor when CHD's share of overhead is larger than BHD's, and below it when BHD's is."""
    out = {}
    for name, guided, keys in (("unguided", False, ("chd0", "bhd0")), ("guided", True, ("chd", "bhd"))):
        if not set(keys) <= set(seconds):
            continue
        ideal = ideal_seconds(cfg_chd, costs, guided)
        out[name] = {"chd": seconds[keys[0]] - ideal["chd"], "bhd": seconds[keys[1]] - ideal["bhd"]}
    return out
