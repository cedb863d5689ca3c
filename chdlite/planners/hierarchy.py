"""What BHD (bhd.py) and CHD (chd.py) share: the data split, the HL diffuser, the classifiers,
the conditions, the noise draws and the assembly of a plan.

Shapes (one plan; B plans stack in front where a function says so):

* tau_g: ``[B, K, 4]`` subgoals (x, y, vx, vy), normalised; tau_g[:, 0] is the start, tau_g[:, -1]
  the goal (both inpainted at every level).
* tau_x: ``[B * N, h, 6]`` segments (x, y, vx, vy, ax, ay), N = K - 1, segment i from subgoal i to
  subgoal i + 1 inclusive; neighbours share an endpoint, so a joined plan has
  L = N (h - 1) + 1 states.
* the subgoal pair of segment i, ``(g_i, g_{i+1})``: ``[B * N, 8]``, the LL's and the segment
  classifier's cond vector in CHD.

Trained components are cached separately (see ``HierConfig``): ``hier-hl`` (HL denoiser, shared
by BHD and CHD), ``bhd-ll`` / ``chd-ll`` (LL denoisers) and ``hier-classifier`` (one per mode).
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Tuple

import numpy as np
import torch
from torch import nn

from chdlite import data as data_lib
from chdlite.configs import HierConfig
from chdlite.diffusion import GaussianDiffusion
from chdlite.guidance import Inpaint
from chdlite.nets import MLPValue, TemporalUnet, ValueNet
from chdlite.planners.base import Plan, check_plan_inputs
from chdlite.planners.diffuser import STATE_DIM, TRANSITION_DIM, state_normalizer, transitions
from chdlite.training import cached, fit, seed_everything, torch_threads

Tensor = torch.Tensor
PAIR_DIM = 2 * STATE_DIM


# ----------------------------------------------------------------------------- networks
def build_diffusion(cfg: HierConfig, device="cpu") -> GaussianDiffusion:
    """One schedule for both levels (the paper uses T = 32 for HL and LL, Table 5), its
    tensors on ``device``."""
    return GaussianDiffusion(cfg.n_diffusion_steps, schedule=cfg.schedule, predict=cfg.predict).to(device)


def on_device(cond: Inpaint, device) -> Inpaint:
    """An Inpaint with its mask and values on ``device`` (``Inpaint.at_indices`` builds on the CPU)."""
    device = torch.device(device)
    if cond.mask.device == device:
        return cond
    return Inpaint(cond.mask.to(device), cond.values.to(device))


def build_hl(cfg: HierConfig) -> TemporalUnet:
    """HL denoiser eps/x0_theta_g(tau^g_t, t): a temporal U-Net over the K subgoals [B, K, 4]."""
    return TemporalUnet(cfg.n_subgoals, STATE_DIM, dim=cfg.hl_dim, dim_mults=cfg.hl_dim_mults)


def build_ll(cfg: HierConfig) -> TemporalUnet:
    """LL denoiser over one segment [B, h, 6]; CHD's reads the noisy subgoal pair as cond [B, 8],
    BHD's (with ``ll_endpoint_cond``) the clean one."""
    cond_dim = 0 if cfg.ll_conditioning == "inpaint" else PAIR_DIM
    return TemporalUnet(cfg.h, TRANSITION_DIM, dim=cfg.ll_dim, dim_mults=cfg.ll_dim_mults, cond_dim=cond_dim)


def build_classifier(cfg: HierConfig, mode: str) -> nn.Module:
    """The classifier network of a mode.

    * ``"hl"``: MLPValue over tau^g_t [B, K, 4] -> [B], the window's total reward (BHD's p(O | tau^g)).
    * ``"segment"``: ValueNet over one segment tau^x_{t,i} [B, h, 6] with cond = its noisy
      subgoal pair [B, 8] -> [B], the segment's reward (CHD's p_phi(O_i | g_{t,i}, tau^x_{t,i})).
      With ``cfg.cls_goal_input`` the cond also holds the plan's goal g_K (clean, inpainted),
      [B, 12]: a segment's reward counts its steps before the *goal* is reached, which its own
      states and subgoal pair cannot tell (held-out R^2 ~0.1 without it, chapter 5).
    * ``"trajectory"``: ValueNet over all N segments concatenated in time [B, N h, 6] with cond =
      the flat subgoals [B, 4K] -> [B], the total reward (the "w/o segment-wise" ablation).
    """
    if mode == "hl":
        return MLPValue(cfg.n_subgoals, STATE_DIM, hidden=cfg.cls_hidden, depth=2)
    if mode == "segment":
        cond_dim = PAIR_DIM + (STATE_DIM if cfg.cls_goal_input else 0)
        return ValueNet(cfg.h, TRANSITION_DIM, dim=cfg.cls_dim, dim_mults=cfg.cls_dim_mults, cond_dim=cond_dim)
    if mode == "trajectory":
        return ValueNet(cfg.n_segments * cfg.h, TRANSITION_DIM, dim=cfg.cls_dim, dim_mults=cfg.cls_dim_mults,
                        cond_dim=cfg.n_subgoals * STATE_DIM)
    raise ValueError(f"no classifier network for mode {mode!r}; choose 'hl', 'segment' or 'trajectory'")


# ----------------------------------------------------------------------------- tensor helpers
def subgoal_pairs(tau_g: Tensor) -> Tensor:
    """(g_i, g_{i+1}) for every segment: [B, K, 4] -> [B * N, 8] (plan-major, then segment)."""
    return torch.cat([tau_g[:, :-1], tau_g[:, 1:]], dim=-1).reshape(-1, PAIR_DIM)


def segment_classifier_cond(tau_g: Tensor, goal_input: bool) -> Tensor:
    """The segment classifier's cond: each segment's pair (g_i, g_{i+1}), and with ``goal_input``
    the plan's goal g_K after it: [B, K, 4] -> [B * N, 8] or [B * N, 12]."""
    pairs = subgoal_pairs(tau_g)
    if not goal_input:
        return pairs
    goal = tau_g[:, -1:].expand(-1, tau_g.shape[1] - 1, -1).reshape(-1, STATE_DIM)
    return torch.cat([pairs, goal], dim=-1)


def join_segments(tau_x: Tensor, n_segments: int) -> Tensor:
    """Join segments without duplicate endpoints: [B * N, h, D] -> [B, N (h-1) + 1, D].

    Segment i contributes its first h - 1 states (the steps it owns, as in
    ``data.segment_rewards``); the last segment also contributes its final state."""
    BN, h, D = tau_x.shape
    x = tau_x.reshape(BN // n_segments, n_segments, h, D)
    body = x[:, :, :-1].reshape(x.shape[0], n_segments * (h - 1), D)
    return torch.cat([body, x[:, -1, -1:]], dim=1)


def subgoal_condition(start: Tensor, goal: Tensor, K: int) -> Inpaint:
    """Inpaint tau^g[:, 0] = start and tau^g[:, -1] = goal (all 4 state dims): [B, K, 4]."""
    return Inpaint.at_indices((start.shape[0], K, STATE_DIM), {0: start, -1: goal})


def segment_endpoint_condition(tau_g: Tensor, h: int) -> Inpaint:
    """BHD's LL condition: segment i's first state = g_i and last state = g_{i+1}, exactly.

    tau_g [B, K, 4] clean subgoals -> an Inpaint for segments [B * N, h, 6]."""
    pairs = subgoal_pairs(tau_g)
    return Inpaint.at_indices((pairs.shape[0], h, TRANSITION_DIM),
                              {0: pairs[:, :STATE_DIM], -1: pairs[:, STATE_DIM:]}, dims=slice(0, STATE_DIM))


def plan_endpoint_condition(start: Tensor, goal: Tensor, n_segments: int, h: int) -> Inpaint:
    """CHD's LL condition: only the known start (segment 1, index 0) and goal (segment N, index
    h - 1) are inpainted; the inner endpoints come from the noisy subgoals via the cond vector.

    start, goal: [B, 4] -> an Inpaint for segments [B * N, h, 6]."""
    B = start.shape[0]
    mask = torch.zeros(B, n_segments, h, TRANSITION_DIM, dtype=torch.bool)
    values = torch.zeros(B, n_segments, h, TRANSITION_DIM, dtype=start.dtype)
    mask[:, 0, 0, :STATE_DIM] = True
    values[:, 0, 0, :STATE_DIM] = start
    mask[:, -1, -1, :STATE_DIM] = True
    values[:, -1, -1, :STATE_DIM] = goal
    return Inpaint(mask.reshape(B * n_segments, h, TRANSITION_DIM), values.reshape(B * n_segments, h, TRANSITION_DIM))


def guidance_var(post) -> Tensor:
    """Sigma_t used to scale a guidance gradient: exp(clipped log posterior variance).

    Diffuser's choice; unlike ``post.var`` it is not 0 at t = 1 (beta_tilde_1 = 0), so the last
    reverse step (CHD's final LL step, P^x_0) can still be guided."""
    return torch.exp(post.log_var)


@dataclass
class Noise:
    """Every Gaussian draw of one plan, made up front in a fixed order so that BHD, CHD-sync and
    CHD-async consume identical noise (the unguided sync and async chains are then the same
    chain in another order and give the same plan).

    g_T [1, K, 4], x_T [N, h, 6]; z_g[t], z_x[t] for t = 1..T (index 0 unused) with the shapes of
    g_T and x_T: the noise added by the reverse step t -> t-1 of each level."""

    g_T: Tensor
    x_T: Tensor
    z_g: Tensor
    z_x: Tensor

    @classmethod
    def draw(cls, seed: int, K: int, N: int, h: int, T: int, device="cpu") -> "Noise":
        g = torch.Generator().manual_seed(int(seed))
        g_T = torch.randn((1, K, STATE_DIM), generator=g)
        x_T = torch.randn((N, h, TRANSITION_DIM), generator=g)
        z_g = torch.randn((T + 1, 1, K, STATE_DIM), generator=g)
        z_x = torch.randn((T + 1, N, h, TRANSITION_DIM), generator=g)
        return cls(*(v.to(device) for v in (g_T, x_T, z_g, z_x)))


# ----------------------------------------------------------------------------- concurrency
class Concurrent:
    """Runs the two independent network evaluations of one round at the same time.

    * ``mode="threads"``: the first callable (the HL call) goes to a persistent worker thread
      while the second (the LL call) runs in the calling thread, so two threads work at once.
      torch releases the GIL inside its ops and a traced network (``HierConfig.trace``) runs its
      whole graph without it, so the two calls overlap. While a plan runs, torch's intra-op
      thread count is set to ``intra_op_threads`` (default: cores // 2, capped by the current
      setting) so the two calls do not oversubscribe the cores, and restored afterwards.
    * On CUDA each of the two threads launches on its own stream (launch overhead overlaps on
      the host, kernels on the device). Untested here: the project's machine has no GPU.
    * ``mode="serial"``: one call after the other in the calling thread (the reference).

    Measured on the 2-core CPU (U-maze sizes: HL [1, 5, 4], LL [4, 32, 6], medians of 280 calls):
    one intra-op thread per call is fastest (the traced LL call: 5.0 ms with 1 thread, 13.7 ms
    with 2, and over a second when another process held a core, as OpenMP threads wait for each
    other). Traced, a round took 4.71 ms with HL-in-worker / LL-in-caller, 5.11 ms with both in
    two pool workers, 4.85 ms serially, against 4.26 ms for the LL call alone; eager modules hold
    the GIL between their ~300 small ops and were slower threaded (8.9 / 9.4 ms) than serial
    (7.8 ms). The overlap hides the HL call, but the HL costs only ~10 % of the LL here.

    Grad mode is thread-local in torch, so the worker runs its callable under ``torch.no_grad()``.
    """

    def __init__(self, mode: str = "threads", device="cpu", intra_op_threads: Optional[int] = None):
        if mode not in ("threads", "serial"):
            raise ValueError(f"parallel mode must be 'threads' or 'serial', got {mode!r}")
        self.mode = mode
        self.device = torch.device(device)
        self.intra_op_threads = intra_op_threads
        self._pool: Optional[ThreadPoolExecutor] = None
        self._streams = None
        self._lock = threading.Lock()

    def _ensure(self):
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="chd-round")
            if self.device.type == "cuda":
                self._streams = [torch.cuda.Stream(device=self.device) for _ in range(2)]

    def _on_stream(self, fn, k, main):
        """Run fn under no_grad, on CUDA stream k (ordered after the caller's stream ``main``)."""
        with torch.no_grad():
            if self._streams is None:
                return fn()
            s = self._streams[k]
            s.wait_stream(main)
            with torch.cuda.stream(s):
                return fn()

    def __call__(self, f: Callable, g: Callable):
        """``(f(), g())``, concurrently in ``threads`` mode."""
        if self.mode == "serial":
            with torch.no_grad():
                return f(), g()
        self._ensure()
        main = torch.cuda.current_stream(self.device) if self._streams is not None else None
        a = self._pool.submit(self._on_stream, f, 0, main)
        b = self._on_stream(g, 1, main)
        a = a.result()
        if main is not None:                  # later work on the caller's stream sees both results
            main.wait_stream(self._streams[0])
            main.wait_stream(self._streams[1])
        return a, b

    @contextmanager
    def session(self):
        """Set the intra-op thread count for the duration of a plan (threads mode on CPU only)."""
        if self.mode != "threads" or self.device.type != "cpu":
            yield
            return
        with self._lock:
            n = self.intra_op_threads or max(1, min(torch.get_num_threads(), (os.cpu_count() or 2) // 2))
            with torch_threads(n):
                yield

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


def trace_network(net: nn.Module, *example) -> nn.Module:
    """``torch.jit.trace`` of an eval-mode denoiser for fixed input shapes (it shares the
    module's parameters). A traced graph runs without the GIL and with less Python overhead per
    op, which is what lets the HL and LL calls of an async round overlap on a CPU (the eager
    module holds the GIL between its ~300 small ops, and two threads then mostly take turns).

    torch 2.13 marks ``jit.trace`` deprecated (the warning is silenced here); ``torch.compile``
    or ``torch.export`` would replace it but neither releases the GIL for a whole call on the
    CPU. If tracing fails the eager module is returned, with a warning.
    """
    import warnings

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            return torch.jit.trace(net, example, check_trace=False)
        except Exception as e:  # an exotic module or a torch without jit: plan eagerly
            warnings.warn(f"torch.jit.trace failed ({type(e).__name__}: {e}); using the eager network")
            return net


# ----------------------------------------------------------------------------- training data
class HierData:
    """The demonstrations of a config, normalised once, with samplers for every component.

    ``stream`` [S, 6] float32 tensor of normalised transitions; ``raw_xy`` [S, 2] for rewards;
    ``starts`` [M] hierarchical window starts (length L windows)."""

    def __init__(self, cfg: HierConfig):
        self.cfg = cfg
        demos = data_lib.demonstrations(maze=cfg.data.maze, n_steps=cfg.data.n_steps, seed=cfg.data.seed,
                                        action_noise=cfg.data.action_noise)
        raw = transitions(demos)
        self.normalizer = data_lib.Normalizer().fit(raw)
        self.stream = torch.as_tensor(self.normalizer.normalize(raw), dtype=torch.float32)
        self.raw = raw
        self.K, self.h, self.N, self.L = cfg.n_subgoals, cfg.h, cfg.n_segments, cfg.plan_length
        self.starts = data_lib.hierarchical_windows(demos, self.K, self.h)
        self.sub_index = torch.as_tensor(data_lib.subgoal_indices(self.K, self.h))

    def draw_starts(self, B: int, g: torch.Generator) -> np.ndarray:
        return self.starts[torch.randint(0, len(self.starts), (B,), generator=g).numpy()]

    def windows(self, s: np.ndarray) -> Tensor:
        """Normalised windows [B, L, 6] at starts s [B]."""
        return self.stream[torch.as_tensor(s)[:, None] + torch.arange(self.L)[None]]

    def rewards(self, s: np.ndarray) -> np.ndarray:
        """Segment rewards [B, N] (``data.segment_rewards``) of the raw windows at starts s."""
        w = self.raw[s[:, None] + np.arange(self.L)[None], :2]
        return data_lib.segment_rewards(w, self.K, self.h, self.cfg.reward_threshold)

    def segments(self, s: np.ndarray, i: Tensor) -> Tensor:
        """Segment i [B] of the windows at s [B]: normalised [B, h, 6]."""
        first = torch.as_tensor(s) + i * (self.h - 1)
        return self.stream[first[:, None] + torch.arange(self.h)[None]]


def reward_scale(cfg: HierConfig) -> float:
    """Classifier nets are trained on rewards times 1 / (h - 1) (a segment's reward then lies in
    [-1, 0], an easy regression target); the planners divide the output by this factor again, so
    that log p(O) = R in steps, up to a constant (p(O = 1 | tau) = exp(R), Appendix D), and
    lambda = 1 is the plain control-as-inference posterior."""
    return 1.0 / (cfg.h - 1)


def _extra(hd: HierData, res) -> dict:
    return {"normalizer": hd.normalizer.state_dict(), "history": res.history, "train_seconds": res.seconds,
             "train_threads": res.threads}


def _train_hl(cfg: HierConfig, progress: bool) -> dict:
    """The HL diffuser on tau^g_0 [B, K, 4] (boundary states of L-step windows), start and goal
    inpainted at every level, the DDPM simple loss (the first term of L_Diff)."""
    hd = HierData(cfg)
    gen = seed_everything(cfg.seed)
    hl, d = build_hl(cfg), build_diffusion(cfg)

    def loss_fn(step, g):
        g0 = hd.windows(hd.draw_starts(cfg.batch_size, g))[:, hd.sub_index, :STATE_DIM]
        cond = subgoal_condition(g0[:, 0], g0[:, -1], cfg.n_subgoals)
        return {"loss_g": d.training_loss(hl, g0, generator=g, condition=cond)}

    res = fit({"hl": hl}, loss_fn, steps=cfg.train_steps, lr=cfg.lr, generator=gen, ema_decay=cfg.ema_decay,
              desc=f"train {cfg.name} HL", progress=progress, lr_warmup=cfg.lr_warmup,
              snapshot_every=cfg.snapshot_every)
    return dict(modules=res.modules, ema=res.ema, extra=_extra(hd, res), snapshots=res.snapshots)


def train_hl(cfg: HierConfig, retrain: bool = False, progress: bool = True) -> dict:
    """The cached HL checkpoint payload (key ``cfg.hl_key()``, shared by BHD and CHD)."""
    return cached("hier-hl", cfg.hl_key(), lambda: _train_hl(cfg, progress), retrain=retrain)


def noisy_classifier_inputs(cfg: HierConfig, d: GaussianDiffusion, hd: HierData, B: int, g: torch.Generator,
                            mode: str, level: Optional[int] = None):
    """One classifier training batch: (x, t, cond, target).

    Noise levels: t ~ U{0..T} (0 = clean, for the final LL step) and the subgoals and the
    segments are noised *to the same level t, independently*, because at sampling time the
    classifier is always evaluated where both levels sit at one level: (tau^g_t, mu_theta_x
    ~ tau^x_t) in an async round t, (tau^g_t, tau^x_t) and (tau^g_{t-1}, mu_x ~ tau^x_{t-1}) in a
    sync step; the integer it receives is that level. The known start and goal stay clean as
    inpainting keeps them at sampling time. ``level`` fixes t for the whole batch (evaluation).
    """
    s = hd.draw_starts(B, g)
    t = torch.randint(0, d.T + 1, (B,), generator=g) if level is None else torch.full((B,), int(level))
    R = torch.as_tensor(hd.rewards(s) * reward_scale(cfg))                    # [B, N]
    w = hd.windows(s)
    g0 = w[:, hd.sub_index, :STATE_DIM]
    cond_g = subgoal_condition(g0[:, 0], g0[:, -1], cfg.n_subgoals)
    g_t = cond_g(d.q_sample(g0, t, generator=g))
    if mode == "hl":
        return g_t, t, None, R.sum(1)
    if mode == "trajectory":
        _, x0 = data_lib.hierarchical_split(w, cfg.n_subgoals, cfg.h)       # [B, N, h, 6]
        x0 = x0.reshape(-1, cfg.h, TRANSITION_DIM)
        cond_x = plan_endpoint_condition(g0[:, 0], g0[:, -1], cfg.n_segments, cfg.h)
        x_t = cond_x(d.q_sample(x0, t.repeat_interleave(cfg.n_segments), generator=g))
        x_t = x_t.reshape(B, cfg.n_segments * cfg.h, TRANSITION_DIM)
        return x_t, t, g_t.flatten(1), R.sum(1)
    # segment: one random segment per window, its pair taken from the noisy subgoals g_t (the
    # start/goal entries clean, as inpainted); its own first/last states clean where it holds
    # the plan's start or goal
    i = torch.randint(0, cfg.n_segments, (B,), generator=g)
    x0 = hd.segments(s, i)
    cond = segment_classifier_cond(g_t, cfg.cls_goal_input)
    pairs = cond.reshape(B, cfg.n_segments, cond.shape[-1])[torch.arange(B), i]
    x_t = d.q_sample(x0, t, generator=g)
    x_t = _clean_plan_endpoints(x_t, x0, i, cfg.n_segments)
    return x_t, t, pairs, R[torch.arange(B), i]


def _clean_plan_endpoints(x_t: Tensor, x0: Tensor, i: Tensor, N: int) -> Tensor:
    """Overwrite the state of index 0 in first segments (i == 0) and index h-1 in last segments
    (i == N-1) with the clean values, as CHD's sampling inpaints the plan's start and goal."""
    mask = torch.zeros_like(x_t, dtype=torch.bool)
    mask[i == 0, 0, :STATE_DIM] = True
    mask[i == N - 1, -1, :STATE_DIM] = True
    return torch.where(mask, x0, x_t)


def _train_classifier(cfg: HierConfig, mode: str, progress: bool) -> dict:
    """L_Classifier (Eq. CHD classifier parameterization loss): squared error between the
    network's output and the (scaled) reward of its segment / window, on noisy inputs."""
    hd = HierData(cfg)
    gen = seed_everything(cfg.seed + 1)
    net, d = build_classifier(cfg, mode), build_diffusion(cfg)

    def loss_fn(step, g):
        x, t, cond, target = noisy_classifier_inputs(cfg, d, hd, cfg.cls_batch_size, g, mode)
        return {"loss_cls": ((net(x, t, cond) - target.float()) ** 2).mean()}

    res = fit({"classifier": net}, loss_fn, steps=cfg.cls_train_steps, lr=cfg.lr, generator=gen,
              ema_decay=cfg.ema_decay, desc=f"train {cfg.name} classifier ({mode})", progress=progress)
    return dict(modules=res.modules, ema=res.ema, extra=_extra(hd, res))


def train_classifier(cfg: HierConfig, mode: Optional[str] = None, retrain: bool = False,
                     progress: bool = True) -> Optional[dict]:
    """The cached classifier payload of ``mode`` (default ``cfg.classifier``); None for "none"."""
    key = cfg.classifier_key(mode)
    if key is None:
        return None
    return cached("hier-classifier", key, lambda: _train_classifier(cfg, key.mode, progress), retrain=retrain)


@torch.no_grad()
def classifier_accuracy(planner: "HierPlanner", mode: Optional[str] = None, levels=None, n: int = 1024,
                        data_seed: int = 12345, seed: int = 0) -> Dict[int, float]:
    """Held-out R^2 of a trained classifier against the noise level: {t: R^2}.

    The inputs are drawn as in training (``noisy_classifier_inputs`` at a fixed level t) from a
    fresh demonstration stream (``data_seed``, not the training data); R^2 = 1 - SSE / SST of
    the predicted (scaled) reward of the segment (``"segment"``) or window (``"hl"``,
    ``"trajectory"``). ``levels`` default: 0, 4, ..., T."""
    import dataclasses

    cfg = planner.cfg
    mode = mode or cfg.classifier
    if mode not in planner.classifiers:
        raise ValueError(f"classifier {mode!r} is not loaded in this planner (loaded: {sorted(planner.classifiers)})")
    if n < 2:
        raise ValueError(f"n must be at least 2 to compute R^2, got {n}")
    held_out = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, seed=data_seed))
    hd = HierData(held_out)
    hd.normalizer = planner.normalizer           # the trained model's scaling, not a refit
    hd.stream = torch.as_tensor(planner.normalizer.normalize(hd.raw), dtype=torch.float32)
    d = build_diffusion(cfg)
    net = planner.classifiers[mode].cpu()
    levels = list(range(0, d.T + 1, 4)) if levels is None else [int(v) for v in levels]
    out = {}
    for t in levels:
        if not 0 <= t <= d.T:
            raise ValueError(f"noise level {t} outside 0..{d.T}")
        g = torch.Generator().manual_seed(seed + t)
        x, tt, cond, target = noisy_classifier_inputs(cfg, d, hd, n, g, mode, level=t)
        pred = net(x, tt, cond).double()
        target = target.double()
        out[t] = float(1.0 - ((pred - target) ** 2).sum() / ((target - target.mean()) ** 2).sum())
    net.to(planner.device)
    return out


def load_module(module: nn.Module, payload: dict, name: str, use_ema: bool = True) -> nn.Module:
    module.load_state_dict(payload["ema" if use_ema else "state"][name])
    return module.eval()


# ----------------------------------------------------------------------------- planner base
class HierPlanner:
    """Shared plumbing of BHD and CHD planners: networks, normaliser, options, plan assembly.

    Build one with ``bhd.train(cfg)`` / ``chd.train(cfg)`` (or ``chdlite.train(cfg)``) or
    ``from_checkpoint``. ``with_options(**sampling_fields)`` returns a planner that shares the
    trained networks and differs only in how it samples (an ablation without retraining).
    """

    kind = "hier"

    def __init__(self, cfg: HierConfig, hl: nn.Module, ll: nn.Module, normalizer, classifiers=None,
                 payloads=None, device="cpu"):
        if cfg.kind != self.kind:
            raise ValueError(f"{type(self).__name__} needs a config of kind {self.kind!r}, got {cfg.kind!r}")
        self.cfg = cfg
        self.device = torch.device(device)
        self.hl, self.ll = hl.to(self.device).eval(), ll.to(self.device).eval()
        self.diffusion = build_diffusion(cfg, self.device)
        self.normalizer = normalizer
        self.states = state_normalizer(normalizer)
        self.classifiers: Dict[str, nn.Module] = classifiers if classifiers is not None else {}
        for m in self.classifiers.values():
            m.to(self.device)
        self.payloads = payloads or {}
        self._concurrent = None
        self._traced = {}
        if cfg.classifier != "none" and cfg.classifier not in self.classifiers:
            raise ValueError(f"config asks for classifier {cfg.classifier!r} but it was not loaded; "
                             f"use with_options(classifier=...) or train(cfg)")

    @property
    def history(self) -> dict:
        return {k: p["extra"].get("history") for k, p in self.payloads.items() if p is not None}

    @property
    def classifier_net(self) -> Optional[nn.Module]:
        return None if self.cfg.classifier == "none" else self.classifiers[self.cfg.classifier]

    def snapshots(self) -> list:
        """Training steps at which both the HL and the LL kept EMA snapshots (``snapshot_every``)."""
        steps = [set(int(k) for k in (self.payloads.get(n) or {}).get("snapshots", {})) for n in ("hl", "ll")]
        return sorted(steps[0] & steps[1])

    def at_snapshot(self, step: int) -> "HierPlanner":
        """The planner with the HL and LL of training step ``step`` (the classifiers stay final)."""
        if step not in self.snapshots():
            raise ValueError(f"no HL/LL snapshot at step {step}; available: {self.snapshots()}")
        hl = build_hl(self.cfg)
        hl.load_state_dict(self.payloads["hl"]["snapshots"][str(step)]["hl"])
        ll = build_ll(self.cfg)
        ll.load_state_dict(self.payloads["ll"]["snapshots"][str(step)]["ll"])
        return type(self)(self.cfg, hl.eval(), ll.eval(), self.normalizer, self.classifiers, self.payloads, self.device)

    def with_options(self, *, progress: bool = False, **kw) -> "HierPlanner":
        """The same trained networks with other sampling fields (``HierConfig.SAMPLING_FIELDS``).
        A classifier mode not loaded yet is trained (``progress``: show its bar) or loaded from
        the cache; nothing else is ever retrained."""
        import dataclasses

        bad = set(kw) - set(HierConfig.SAMPLING_FIELDS)
        if bad:
            raise TypeError(f"with_options changes sampling fields only ({', '.join(HierConfig.SAMPLING_FIELDS)}); "
                            f"{sorted(bad)} would need retraining: use chdlite.train(dataclasses.replace(cfg, ...))")
        cfg = dataclasses.replace(self.cfg, **kw)
        # copies: the new planner may hold one more classifier; this one stays as it was
        classifiers, payloads = dict(self.classifiers), dict(self.payloads)
        if cfg.classifier != "none" and cfg.classifier not in classifiers:
            payload = train_classifier(cfg, cfg.classifier, progress=progress)
            classifiers[cfg.classifier] = load_module(build_classifier(cfg, cfg.classifier), payload,
                                                      "classifier").to(self.device)
            payloads[f"classifier-{cfg.classifier}"] = payload
        new = type(self)(cfg, self.hl, self.ll, self.normalizer, classifiers, payloads, self.device)
        new._traced = self._traced            # the same networks: share their traces
        return new

    # -- helpers for plan() ---------------------------------------------------------------------
    def hl_net(self) -> Callable:
        """The HL denoiser to call in plan(): traced for [1, K, 4] inputs when ``cfg.trace``."""
        if not self.cfg.trace:
            return self.hl
        if "hl" not in self._traced:
            K = self.cfg.n_subgoals
            self._traced["hl"] = trace_network(self.hl, torch.zeros(1, K, STATE_DIM, device=self.device),
                                               self._t(1, 1))
        return self._traced["hl"]

    def ll_net(self) -> Callable:
        """The LL denoiser to call in plan(): traced for [N, h, 6] inputs (and the [N, 8] cond of
        CHD) when ``cfg.trace``."""
        if not self.cfg.trace:
            return self.ll
        if "ll" not in self._traced:
            c = self.cfg
            ex = [torch.zeros(c.n_segments, c.h, TRANSITION_DIM, device=self.device), self._t(1, c.n_segments)]
            if self.ll.embed.cond_dim:
                ex.append(torch.zeros(c.n_segments, PAIR_DIM, device=self.device))
            self._traced["ll"] = trace_network(self.ll, *ex)
        return self._traced["ll"]

    def _endpoints(self, obs, goal_xy) -> Tuple[Tensor, Tensor]:
        obs, goal_xy = check_plan_inputs(obs, goal_xy)
        s0 = self.states.normalize(obs[None])
        sg = self.states.normalize(np.array([[goal_xy[0], goal_xy[1], 0.0, 0.0]]))
        f = lambda a: torch.as_tensor(a, dtype=torch.float32, device=self.device)
        return f(s0), f(sg)

    def _t(self, t: int, n: int) -> Tensor:
        return torch.full((n,), t, dtype=torch.long, device=self.device)

    def conditions(self, s0: Tensor, sg: Tensor):
        """(HL condition on tau^g, plan-endpoint condition on the segments), on the device."""
        c = self.cfg
        return (on_device(subgoal_condition(s0, sg, c.n_subgoals), self.device),
                on_device(plan_endpoint_condition(s0, sg, c.n_segments, c.h), self.device))

    def _plan(self, tau_g: Tensor, tau_x: Tensor, info: dict, frames_g=None, frames_x=None) -> Plan:
        """Assemble a Plan in env units from tau^g_0 [1, K, 4] and tau^x_0 [N, h, 6]."""
        traj = self.normalizer.unnormalize(join_segments(tau_x, self.cfg.n_segments)[0].cpu().numpy())
        subgoals = self.states.unnormalize(tau_g[0].cpu().numpy())
        info = dict(info, subgoal_index=data_lib.subgoal_indices(self.cfg.n_subgoals, self.cfg.h))
        if frames_g is not None:
            info["subgoal_frames"] = self.states.unnormalize(torch.cat(frames_g).cpu().numpy())
            joined = torch.cat([join_segments(f, self.cfg.n_segments) for f in frames_x])
            info["frames"] = self.normalizer.unnormalize(joined.cpu().numpy())
            info["segment_frames"] = self.normalizer.unnormalize(torch.stack(frames_x).cpu().numpy())
        return Plan(states=traj[:, :STATE_DIM], actions=traj[:, STATE_DIM:], subgoals=subgoals, info=info)

    def _noise(self, seed: int) -> Noise:
        c = self.cfg
        return Noise.draw(seed, c.n_subgoals, c.n_segments, c.h, c.n_diffusion_steps, self.device)

    def to(self, device) -> "HierPlanner":
        self.device = torch.device(device)
        self.hl.to(self.device)
        self.ll.to(self.device)
        for m in self.classifiers.values():
            m.to(self.device)
        self.diffusion = build_diffusion(self.cfg, self.device)
        self._concurrent = None
        self._traced = {}
        return self


def load_payloads(cfg: HierConfig, ll_kind: str, train_ll: Callable[[], dict], retrain: bool, progress: bool):
    """The HL, LL and classifier payloads of a config (each trained only if not cached)."""
    if cfg.ll_conditioning.startswith("inpaint"):
        ll_kind = "bhd-ll"            # BHD's LL, and CHD's "hl_x0" variant: one checkpoint
    payloads = {"hl": train_hl(cfg, retrain=retrain, progress=progress),
                "ll": cached(ll_kind, cfg.ll_key(), train_ll, retrain=retrain)}
    if cfg.classifier != "none":
        payloads[f"classifier-{cfg.classifier}"] = train_classifier(cfg, retrain=retrain, progress=progress)
    return payloads


def modules_from_payloads(cfg: HierConfig, payloads: dict, use_ema: bool = True):
    hl = load_module(build_hl(cfg), payloads["hl"], "hl", use_ema)
    ll = load_module(build_ll(cfg), payloads["ll"], "ll", use_ema)
    classifiers = {}
    for k, p in payloads.items():
        if k.startswith("classifier-") and p is not None:
            mode = k[len("classifier-"):]
            classifiers[mode] = load_module(build_classifier(cfg, mode), p, "classifier", use_ema)
    normalizer = data_lib.Normalizer.from_state_dict(payloads["hl"]["extra"]["normalizer"])
    for k, p in payloads.items():
        if p is not None and p["extra"]["normalizer"] != payloads["hl"]["extra"]["normalizer"]:
            raise ValueError(f"component {k!r} was trained with another normaliser than the HL")
    return hl, ll, classifiers, normalizer
