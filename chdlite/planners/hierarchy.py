"""What BHD (bhd.py) and CHD (chd.py) share: the two denoisers, their training, the noise of a
plan, loading, and the planner base class that assembles a plan.

Shapes and the HL/LL layout are in :mod:`chdlite.hierarchical_data`, the classifiers in
:mod:`chdlite.classifiers`, the parallel round runtime in :mod:`chdlite.concurrency`.

Trained components are cached separately, each under its key (``HierConfig.key``):
``hier-hl`` (the HL denoiser, shared by BHD and CHD), ``bhd-ll`` (the inpainting LL: BHD's and
CHD's ``"hl_x0"`` variant), ``chd-ll`` (the noisy-pair LLs) and ``hier-classifier`` (one per mode).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import Callable, Dict, Optional, Tuple

import torch
from torch import nn

from chdlite import windows as windows_lib
from chdlite.classifiers import build_classifier, hl_log_p, train_classifier
from chdlite.concurrency import trace_network
from chdlite.hier_configs import HierConfig
from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import for_config, layout_for
from chdlite.guidance import ValueGuide
from chdlite.hierarchical_data import (MAZE, hier_data, inpainting_ll_batch, noisy_pair_ll_batch,
                                       plan_endpoint_condition, subgoal_pairs)
from chdlite.nets import TemporalUnet
from chdlite.self_conditioning import SelfConditionedChain, training_denoiser
from chdlite.training import cached, checkpoint_path, fit, seed_everything
from chdlite.workers import missing, run_jobs

Tensor = torch.Tensor


# ----------------------------------------------------------------------------- networks
def build_hl(cfg: HierConfig) -> TemporalUnet:
    """HL denoiser eps/x0_theta_g(tau^g_t, t): a temporal U-Net over the K subgoals [B, K, 4]
    (the kitchen's: [B, 11, 224]); with ``cfg.self_condition`` it also reads its previous estimate."""
    D = layout_for(cfg).state_dim
    return TemporalUnet(cfg.n_subgoals, D, dim=cfg.hl_dim, dim_mults=cfg.hl_dim_mults,
                        in_dim=2 * D if cfg.self_condition else None)


def build_ll(cfg: HierConfig) -> TemporalUnet:
    """LL denoiser over one segment [B, h, 6] (kitchen: [B, h, 16]); with ``cfg.ll_cond_vector`` it
    also reads a subgoal pair [B, 8] ([B, 448]) as its cond vector (CHD's noisy pair, or BHD's
    clean one)."""
    D = layout_for(cfg).row_dim
    return TemporalUnet(cfg.h, D, dim=cfg.ll_dim, dim_mults=cfg.ll_dim_mults, cond_dim=ll_cond_dim(cfg),
                        in_dim=2 * D if cfg.self_condition else None)


def ll_cond_dim(cfg: HierConfig) -> int:
    """Width of the LL's cond vector: 0, the pair (8), or the pair and a flag that says whether
    it is present (9, an LL trained with ``ll_cond_dropout`` for classifier-free guidance)."""
    if not cfg.ll_cond_vector:
        return 0
    return layout_for(cfg).pair_dim + (1 if cfg.ll_cond_dropout > 0 else 0)


def levels(t: int, n: int, device="cpu") -> Tensor:
    """The diffusion step t for a batch of n: a [n] long tensor."""
    return torch.full((n,), t, dtype=torch.long, device=device)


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
    def draw(cls, seed: int, K: int, N: int, h: int, T: int, device="cpu", layout=None) -> "Noise":
        lay = MAZE if layout is None else layout
        g = torch.Generator().manual_seed(int(seed))
        g_T = torch.randn((1, K, lay.state_dim), generator=g)
        x_T = torch.randn((N, h, lay.row_dim), generator=g)
        z_g = torch.randn((T + 1, 1, K, lay.state_dim), generator=g)
        z_x = torch.randn((T + 1, N, h, lay.row_dim), generator=g)
        return cls(*(v.to(device) for v in (g_T, x_T, z_g, z_x)))


# ----------------------------------------------------------------------------- training
def _train_hl(cfg: HierConfig, progress: bool) -> dict:
    """The HL diffuser on tau^g_0 [B, K, 4] (boundary states of L-step windows), start and goal
    inpainted at every level, the DDPM simple loss (the HL term of L_Diff, App. D.1)."""
    hd = hier_data(cfg)
    gen = seed_everything(cfg.seed)
    hl, d = build_hl(cfg), GaussianDiffusion.for_config(cfg)
    domain = for_config(cfg, hd.normalizer)

    def loss_fn(step, g):
        g0 = hd.subgoals(hd.draw_starts(cfg.batch_size, g))
        cond = domain.hl_condition(g0[:, 0], g0[:, -1], cfg.n_subgoals)
        f = training_denoiser(hl, g) if cfg.self_condition else hl
        return {"loss_g": d.training_loss(f, g0, generator=g, condition=cond)}

    lr, steps = cfg.hl_optimisation
    res = fit({"hl": hl}, loss_fn, steps=steps, lr=lr, generator=gen, ema_decay=cfg.hl_ema,
              desc=f"train {cfg.name} HL", progress=progress, lr_warmup=cfg.lr_warmup,
              lr_schedule=cfg.hl_lr_schedule, snapshot_every=cfg.snapshot_every)
    return res.checkpoint_parts(hd.normalizer)


def _train_ll(cfg: HierConfig, progress: bool) -> dict:
    """The LL denoiser, ``ll_batch_size`` segments per step, the DDPM simple loss: the inpainting
    LL (``cfg.ll_input == "inpaint"``, BHD's, App. B) on any h-step window with clean endpoints,
    or CHD's LL term of L_Diff (App. D.1) with the noisy subgoal pair (``"cond"``, ``"cond+inpaint"``)."""
    hd = hier_data(cfg)
    gen = seed_everything(cfg.seed)
    ll, d = build_ll(cfg), GaussianDiffusion.for_config(cfg)

    def loss_fn(step, g):
        if cfg.ll_input == "inpaint":
            x0, t, pair, cond = inpainting_ll_batch(cfg, hd, cfg.ll_batch_size, g)
        else:
            x0, t, pair, cond = noisy_pair_ll_batch(cfg, d, hd, cfg.ll_batch_size, g)
        extra = () if pair is None else (pair,)
        f = training_denoiser(ll, g) if cfg.self_condition else ll
        return {"loss_x": d.training_loss(lambda x, tt: f(x, tt, *extra), x0, generator=g, condition=cond, t=t)}

    res = fit({"ll": ll}, loss_fn, steps=cfg.train_steps, lr=cfg.lr, generator=gen, ema_decay=cfg.ema_decay,
              desc=f"train {cfg.name} LL", progress=progress, lr_warmup=cfg.lr_warmup,
              snapshot_every=cfg.snapshot_every)
    return res.checkpoint_parts(hd.normalizer)


def train_hl(cfg: HierConfig, retrain: bool = False, progress: bool = True) -> dict:
    """The cached HL checkpoint payload (key ``cfg.key("hl")``, shared by BHD and CHD)."""
    return cached("hier-hl", cfg.key("hl"), lambda: _train_hl(cfg, progress), retrain=retrain)


def _ll_kind(cfg: HierConfig) -> str:
    return "bhd-ll" if cfg.ll_input == "inpaint" else "chd-ll"


def train_ll(cfg: HierConfig, retrain: bool = False, progress: bool = True) -> dict:
    """The cached LL checkpoint payload (key ``cfg.key("ll")``): ``bhd-ll`` for the inpainting LL
    (BHD's, and CHD's ``"hl_x0"``: one checkpoint), ``chd-ll`` for the noisy-pair LLs."""
    return cached(_ll_kind(cfg), cfg.key("ll"), lambda: _train_ll(cfg, progress), retrain=retrain)


def _train_component(cfg: HierConfig, component: str, retrain: bool) -> None:
    """Train one component into the cache (what a :class:`~chdlite.workers.Job` of
    :func:`training_jobs` runs in its child process)."""
    if component == "hl":
        train_hl(cfg, retrain)
    elif component == "ll":
        train_ll(cfg, retrain)
    else:
        train_classifier(cfg, retrain=retrain)


def training_jobs(cfg: HierConfig, retrain: bool = False, parts=None) -> list:
    """The components of ``cfg`` that are not in the cache yet (all of them with ``retrain``), as
    :class:`~chdlite.workers.Job` s, the LL first: its segments make it the slowest to train, so
    it starts first when there are more jobs than processes. ``parts``: only these of ``"ll"``,
    ``"hl"``, ``"classifier"`` (the config's own classifier); None means all of them."""
    known = ("ll", "hl") + (("classifier",) if cfg.classifier_key() is not None else ())
    if parts is not None:
        unknown = [p for p in parts if p not in known]
        if unknown or not parts:
            raise ValueError(f"{cfg.name} has no part(s) {unknown or list(parts)}; its parts are {list(known)}"
                             + ("" if cfg.classifier_key() is not None else " (classifier='none')"))
    comps = [("ll", _ll_kind(cfg), cfg.key("ll")), ("hl", "hier-hl", cfg.key("hl"))]
    if cfg.classifier_key() is not None:
        comps.append((f"classifier-{cfg.classifier}", "hier-classifier", cfg.classifier_key()))
    chosen = [c for part, c in zip(known, comps) if parts is None or part in parts]
    return [job for name, kind, key in chosen
            for job in missing(f"{cfg.name} {name}", checkpoint_path(kind, key),
                               partial(_train_component, cfg, name, retrain), partial(hier_data, cfg), retrain)]


def load_payloads(cfg: HierConfig, retrain: bool = False, progress: bool = True) -> dict:
    """The HL, LL and classifier payloads of a config (each trained only if not cached). With
    ``$CHDLITE_TRAIN_PROCESSES`` above 1 the missing ones train side by side in child processes
    (:mod:`chdlite.workers`) before they are loaded."""
    if run_jobs(training_jobs(cfg, retrain), progress):
        retrain = False                      # just trained: load them
    payloads = {"hl": train_hl(cfg, retrain, progress), "ll": train_ll(cfg, retrain, progress)}
    if cfg.classifier != "none":
        payloads[f"classifier-{cfg.classifier}"] = train_classifier(cfg, retrain=retrain, progress=progress)
    return payloads


def load_module(module: nn.Module, payload: dict, name: str, use_ema: bool = True) -> nn.Module:
    module.load_state_dict(payload["ema" if use_ema else "state"][name])
    return module.eval()


def modules_from_payloads(cfg: HierConfig, payloads: dict, use_ema: bool = True):
    """(hl, ll, {mode: classifier}, normaliser) from checkpoint payloads; every component must
    have been trained on data scaled by the same normaliser."""
    hl = load_module(build_hl(cfg), payloads["hl"], "hl", use_ema)
    ll = load_module(build_ll(cfg), payloads["ll"], "ll", use_ema)
    classifiers = {}
    for k, p in payloads.items():
        if k.startswith("classifier-") and p is not None:
            mode = k[len("classifier-"):]
            classifiers[mode] = load_module(build_classifier(cfg, mode), p, "classifier", use_ema)
    normalizer = windows_lib.Normalizer.from_state_dict(payloads["hl"]["extra"]["normalizer"])
    for k, p in payloads.items():
        if p is not None and p["extra"]["normalizer"] != payloads["hl"]["extra"]["normalizer"]:
            raise ValueError(f"component {k!r} was trained with another normaliser than the HL")
    return hl, ll, classifiers, normalizer


# ----------------------------------------------------------------------------- planner base
class HierPlanner:
    """Shared plumbing of BHD and CHD planners: networks, domain, options, plan assembly.

    Build one with ``chdlite.train(cfg)`` or ``from_checkpoint``. ``with_options(**sampling_fields)``
    returns a planner that shares the trained networks and differs only in how it samples (an
    ablation without retraining); a subclass's ``HOOKS`` name the functions a caller may pass in
    the same way (e.g. CHD's ``hl_guidance=fn``). A planner keeps no per-plan state on itself.

    ==============================  ===========  ==============================================
    ``plan(obs, goal_xy, seed)``    Shape        Description
    ==============================  ===========  ==============================================
    obs                             (4,)         start state (x, y, vx, vy), env units
    goal_xy                         (2,)         goal position (the goal state has zero velocity)
    -> ``Plan.states``              [L, 4]       L = (K-1)(h-1)+1 joined segment states
    -> ``Plan.actions``             [L, 2]       planned actions
    -> ``Plan.subgoals``            [K, 4]       tau^g_0, first = start, last = goal
    -> ``Plan.info["rounds"]``      int          sequential network rounds of the plan
    ==============================  ===========  ==============================================

    In the kitchen (a config whose ``data`` is a ``KitchenDataConfig``) the request is
    ``plan(initial_state, goal_state, seed)`` and the answer a ``TokenPlan``: actions [N h, 2]
    and subgoals [K, 14, 2] as token ids (``KitchenDomain.hier_plan``).

    A start or goal outside the maze or in a wall is refused (``MazeDomain.endpoints``).
    """

    kind = "hier"
    HOOKS: Tuple[str, ...] = ()

    def __init__(self, cfg: HierConfig, hl: nn.Module, ll: nn.Module, normalizer, classifiers=None,
                 payloads=None, device="cpu", **hooks):
        if cfg.kind != self.kind:
            raise ValueError(f"{type(self).__name__} needs a config of kind {self.kind!r}, got {cfg.kind!r}")
        unknown = set(hooks) - set(self.HOOKS)
        if unknown:
            raise TypeError(f"{type(self).__name__} takes the hooks {list(self.HOOKS)}, not {sorted(unknown)}")
        self.cfg = cfg
        self.device = torch.device(device)
        self.hl, self.ll = hl.to(self.device).eval(), ll.to(self.device).eval()
        self.diffusion = GaussianDiffusion.for_config(cfg, self.device)
        self.normalizer = normalizer
        self.domain = for_config(cfg, normalizer)
        self.layout = self.domain.layout
        self.classifiers: Dict[str, nn.Module] = classifiers if classifiers is not None else {}
        for m in self.classifiers.values():
            m.to(self.device)
        self.payloads = payloads or {}
        self.hooks: Dict[str, Callable] = {k: v for k, v in hooks.items() if v is not None}
        self._traced: Dict[str, nn.Module] = {}
        self._chains: Dict[str, SelfConditionedChain] = {}
        if cfg.classifier != "none" and cfg.classifier not in self.classifiers:
            raise ValueError(f"config asks for classifier {cfg.classifier!r} but it was not loaded; "
                             f"use with_options(classifier=...) or train(cfg)")

    @classmethod
    def from_checkpoint(cls, cfg: HierConfig, payloads: dict, use_ema: bool = True, device="cpu"):
        """``payloads``: {"hl": ..., "ll": ..., "classifier-<mode>": ...} checkpoint payloads."""
        hl, ll, classifiers, normalizer = modules_from_payloads(cfg, payloads, use_ema)
        return cls(cfg, hl, ll, normalizer, classifiers, payloads, device)

    @property
    def history(self) -> dict:
        return {k: p["extra"].get("history") for k, p in self.payloads.items() if p is not None}

    @property
    def classifier_net(self) -> Optional[nn.Module]:
        return None if self.cfg.classifier == "none" else self.classifiers[self.cfg.classifier]

    def _sibling(self, cfg: HierConfig, hl: nn.Module, ll: nn.Module, classifiers, payloads, hooks):
        return type(self)(cfg, hl, ll, self.normalizer, classifiers, payloads, self.device, **hooks)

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
        return self._sibling(self.cfg, hl.eval(), ll.eval(), self.classifiers, self.payloads, self.hooks)

    def with_options(self, *, progress: bool = False, **kw) -> "HierPlanner":
        """The same trained networks with other sampling fields (``HierConfig.SAMPLING_FIELDS``)
        and hooks (``HOOKS``; ``None`` restores the planner's own method). A classifier mode not
        loaded yet is trained (``progress``: show its bar) or loaded from the cache; nothing else
        is ever retrained."""
        hooks = {k: kw.pop(k) for k in list(kw) if k in self.HOOKS}
        bad = set(kw) - set(HierConfig.SAMPLING_FIELDS)
        if bad:
            hooks_text = (f"the hooks {', '.join(self.HOOKS)}" if self.HOOKS else
                          f"no hooks ({type(self).__name__} has none)")
            raise TypeError(f"with_options takes sampling fields ({', '.join(HierConfig.SAMPLING_FIELDS)}) and "
                            f"{hooks_text}; {sorted(bad)} are neither (a model field needs retraining: "
                            f"chdlite.train(dataclasses.replace(cfg, ...)))")
        cfg = dataclasses.replace(self.cfg, **kw)
        # copies: the new planner may hold one more classifier; this one stays as it was
        classifiers, payloads = dict(self.classifiers), dict(self.payloads)
        if cfg.classifier != "none" and cfg.classifier not in classifiers:
            payload = train_classifier(cfg, cfg.classifier, progress=progress)
            classifiers[cfg.classifier] = load_module(build_classifier(cfg, cfg.classifier), payload,
                                                      "classifier").to(self.device)
            payloads[f"classifier-{cfg.classifier}"] = payload
        new = self._sibling(cfg, self.hl, self.ll, classifiers, payloads, {**self.hooks, **hooks})
        new._traced = self._traced            # the same networks: share their traces
        return new

    # -- helpers for plan() ---------------------------------------------------------------------
    def hl_net(self) -> Callable:
        """The HL denoiser to call in plan(): traced for [1, K, 4] inputs when ``cfg.trace``; with
        ``cfg.self_condition``, this planner's HL :class:`SelfConditionedChain` around it."""
        net = self.hl
        if self.cfg.trace:
            if "hl" not in self._traced:
                K = self.cfg.n_subgoals
                self._traced["hl"] = trace_network(self.hl, torch.zeros(1, K, self.hl.in_dim, device=self.device),
                                                   levels(1, 1, self.device))
            net = self._traced["hl"]
        return self._chain("hl", net)

    def ll_net(self) -> Callable:
        """The LL denoiser to call in plan(): traced for [N, h, 6] inputs (and the [N, 8] cond
        vector where the LL reads one) when ``cfg.trace``; self-conditioned as :meth:`hl_net`."""
        net = self.ll
        if self.cfg.trace:
            if "ll" not in self._traced:
                c = self.cfg
                example = torch.zeros(1, c.n_subgoals, self.layout.state_dim, device=self.device)
                ex = [torch.zeros(c.n_segments, c.h, self.ll.in_dim, device=self.device),
                      levels(1, c.n_segments, self.device), *self.ll_cond(example)]
                self._traced["ll"] = trace_network(self.ll, *ex)
            net = self._traced["ll"]
        return self._chain("ll", net)

    def _chain(self, level: str, net: Callable) -> Callable:
        """``net`` itself, or (``cfg.self_condition``) the level's chain, kept across this planner's
        calls so that each step reads the previous one's estimate (a plan's first step, t = T,
        starts the chain over)."""
        if not self.cfg.self_condition:
            return net
        chain = self._chains.get(level)
        if chain is None or chain.net is not net:
            chain = self._chains[level] = SelfConditionedChain(net, self.diffusion.T)
        return chain

    def ll_cond(self, tau_g: Tensor) -> tuple:
        """The LL's extra inputs for subgoals tau_g [1, K, 4]: ``(pairs [N, 8],)`` where the LL
        reads a cond vector (``cfg.ll_cond_vector``; with the presence flag, [N, 9], for an LL
        trained with ``ll_cond_dropout``), else ``()``."""
        if not self.cfg.ll_cond_vector:
            return ()
        return self.ll_cond_from_pairs(subgoal_pairs(tau_g))

    def ll_cond_from_pairs(self, pairs: Tensor) -> tuple:
        """The LL's extra inputs for given subgoal pairs [M, 8]: ``(pairs,)``, with the presence
        flag appended ([M, 9]) for an LL trained with ``ll_cond_dropout``; ``()`` without a cond
        vector. Diagnostics that build their own pairs go through here, so that they feed an LL
        the width it was trained on."""
        if not self.cfg.ll_cond_vector:
            return ()
        if self.cfg.ll_cond_dropout > 0:
            pairs = torch.cat([pairs, torch.ones_like(pairs[:, :1])], dim=-1)
        return (pairs,)

    def ll_null_cond(self, n: int) -> Tensor:
        """The cond vector of an absent pair for n segments, [n, 9] zeros (flag 0), as in training."""
        return torch.zeros(n, ll_cond_dim(self.cfg), device=self.device)

    def conditions(self, s0: Tensor, sg: Tensor):
        """(HL condition on tau^g, plan-endpoint condition on the segments) for the normalised
        start s0 [1, 4] and goal sg [1, 4], on the device."""
        c = self.cfg
        return (self.domain.hl_condition(s0, sg, c.n_subgoals).to(self.device),
                plan_endpoint_condition(s0, sg, c.n_segments, c.h, self.layout).to(self.device))

    def noise(self, seed: int) -> Noise:
        """Every draw of the plan with ``seed`` (:class:`Noise`); with ``cfg.hl_noise_scale`` alpha != 1
        the HL's draws are alpha times the standard ones (low-temperature sampling of tau^g, a
        named variant; the LL's draws are never scaled)."""
        c = self.cfg
        z = Noise.draw(seed, c.n_subgoals, c.n_segments, c.h, c.n_diffusion_steps, self.device, self.layout)
        if c.hl_noise_scale != 1.0:
            z = dataclasses.replace(z, g_T=z.g_T * c.hl_noise_scale, z_g=z.z_g * c.hl_noise_scale)
        return z

    def assemble(self, tau_g: Tensor, tau_x: Tensor, info: dict, frames_g=None, frames_x=None):
        """The domain's plan from tau^g_0 [1, K, D_g] and tau^x_0 [N, h, D_x] (and the chains'
        frames, lists of those shapes, when given): ``domain.hier_plan``."""
        return self.domain.hier_plan(tau_g, tau_x, self.cfg.n_segments, info, frames_g, frames_x)

    def hl_value_guide(self, cond_g, calls: Optional[list] = None) -> Optional[ValueGuide]:
        """BHD's HL classifier guidance (Appendix B), also CHD's ``classifier="hl"`` ablation:
        J(mu) = grad log p(O | tau^g)|_{tau^g = mu} (``classifiers.hl_log_p``), scaled by
        lambda_g Sigma_t, in the guidance window; None without the HL classifier or with
        lambda_g = 0. ``calls``, if given, gets one entry per classifier evaluation (list.append
        is atomic, so it may run in CHD's HL worker thread)."""
        c = self.cfg
        if c.classifier != "hl" or c.lambda_g == 0:
            return None
        value = hl_log_p(self.classifiers["hl"], c, cond_g)
        if calls is not None:
            counted = value

            def value(x, t):
                calls.append(1)
                return counted(x, t)

        return ValueGuide(value, scale=c.lambda_g, n_guide_steps=c.n_guide_steps, t_stopgrad=c.t_stopgrad,
                          t_max=c.t_max, condition=cond_g)

    def to(self, device) -> "HierPlanner":
        self.device = torch.device(device)
        self.hl.to(self.device)
        self.ll.to(self.device)
        for m in self.classifiers.values():
            m.to(self.device)
        self.diffusion = GaussianDiffusion.for_config(self.cfg, self.device)
        self._traced = {}
        return self
