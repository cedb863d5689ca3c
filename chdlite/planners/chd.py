"""Coupled Hierarchical Diffusion (CHD), Sec. 3.2, Appendix D and Algorithms 1-2 of the paper.

Symbols as in the paper: tau_g = tau^g (subgoals, [1, K, 4]), tau_x = tau^x (the N = K-1
segments, [N, h, 6]), t the diffusion step (1..T), lambda_g / lambda_x the guidance scales.

Model (Eq. CHD reverse, Eq. chd LL segment):

    p(tau^g_{0:T}, tau^x_{0:T}) = p(tau^g_T) p(tau^x_T)
        prod_t p_theta_g(tau^g_{t-1} | tau^g_t) prod_i p_theta_x(tau^x_{t-1,i} | g_{t-1,i}, tau^x_{t,i})

* HL: the same subgoal diffuser as BHD's (the shared ``hier-hl`` checkpoint).
* LL: eps/x0_theta_x(g_{t-1,i}, tau^x_{t,i}, t), a temporal U-Net over one segment whose cond
  vector is the segment's NOISY subgoal pair (g_{t-1,i}, g_{t-1,i+1}) [8]; in training the pair
  is the window's own subgoals noised to level t-1 independently of the segment's noise
  (L_Diff, Eq. CHD diff parameterization loss). The plan's start (segment 1, index 0) and goal
  (segment N, index h-1) are inpainted exactly, in training and sampling.
* Classifier: p_phi(O_i | g_{t,i}, tau^x_{t,i}, t), ONE ValueNet shared by all segments (cond =
  the segment's noisy pair), trained on segment rewards (L_Classifier); log p(O_{1:N}) = sum_i
  of its outputs (Eq. chd classifier segment). Ablations: ``classifier="hl"`` (BHD's HL-only
  classifier), ``"trajectory"`` (one net over all segments and subgoals), ``"none"``;
  ``lambda_g=0`` removes the LL -> HL feedback.

Sampling: Algorithm 2 (``schedule_mode="async"``, T+1 sequential rounds, the HL and LL calls of
a round run concurrently) or the synchronous chain (``"sync"``, 2T rounds) for comparison.

How the subgoals reach the LL (``HierConfig.ll_subgoal_input``, a model field):

* ``"cond"`` (the paper's eps_theta_x(g_{t-1,i}, tau^x_{t,i}, t)): the noisy pair as the cond
  vector only.
* ``"cond+inpaint"``: also the pair at tau^x_t's own level written into the segment's endpoint
  states (replacement with the HL chain's noisy values, no loss there).
* ``"hl_x0"`` (the registered configs' default; not the paper's): BHD's LL, inpainted with the
  HL's current clean estimate x0_theta_g(tau^g_t) from the round before, so the async schedule,
  the coupled classifier and the LL -> HL gradient are all kept.

Why the default deviates (measured in chapter 5, ``cond_reliance`` / ``subgoal_adherence``):
trained with L_Diff, the "cond" LL learns to believe its own noisy states about where a segment
ends and to all but ignore the pair (the segment's endpoint states are noised like the pair, and
its neighbours carry the same information, so the pair is redundant in training). At sampling
the HL chain ignores tau^x (CHD's simplification), so the two drift apart and the segments miss
their subgoals and each other; success falls far below BHD's even without guidance.
"""
from __future__ import annotations

import math
import time
from typing import Optional, Tuple

import torch

from chdlite.configs import HierConfig
from chdlite.guidance import ValueGuide
from chdlite.planners import hierarchy as H
from chdlite.planners.base import Plan
from chdlite.planners.diffuser import STATE_DIM, TRANSITION_DIM
from chdlite.training import fit, seed_everything

Tensor = torch.Tensor


def build(cfg: HierConfig):
    """(hl, ll, diffusion) of a CHD config; the LL reads an 8-value cond (the noisy pair)."""
    if cfg.kind != "chd":
        raise ValueError(f"chd.build needs kind 'chd', got {cfg.kind!r}")
    return H.build_hl(cfg), H.build_ll(cfg), H.build_diffusion(cfg)


class CHDPlanner(H.HierPlanner):
    """CHD: HL and LL denoised together, coupled by the segment-wise classifier.

    ``plan(obs, goal_xy, seed)`` returns a Plan with states [L, 4], actions [L, 2], subgoals
    [K, 4]; ``info`` holds ``rounds`` (T+1 async, 2T sync), call counts and ``seconds``."""

    kind = "chd"

    # -- the two denoisers ----------------------------------------------------------------------
    def hl_step_mean(self, tau_g: Tensor, t: int, hl_guide: Optional[ValueGuide]):
        """mu_theta_g(tau^g_t, t) and Sigma^g_t (Eq. CHD HL reverse); with the ``"hl"`` classifier
        ablation also BHD's HL guidance of that mean. Returns (posterior, mean)."""
        d = self.diffusion
        tt = self._t(t, tau_g.shape[0])
        post = d.p_mean_variance(self.hl_net()(tau_g, tt), tau_g, tt)
        post.x0 = self._cond_g(post.x0)           # the clean estimate, start and goal exact
        mean = post.mean
        if hl_guide is not None:
            mean = hl_guide(mean, H.guidance_var(post), tt)
        return post, mean

    def ll_step_mean(self, tau_x: Tensor, t: int, tau_g: Tensor, tau_g_in: Optional[Tensor] = None,
                     g0_hat: Optional[Tensor] = None):
        """mu_theta_x(tau^x_t, g_{t-1}, t) for all N segments at once (Eq. chd LL segment): tau_x
        [N, h, 6] at level t, tau_g [1, K, 4] the subgoals one level ahead (t-1), whose pairs are
        the cond vectors. Returns the posterior of the step t -> t-1.

        ``ll_subgoal_input="cond+inpaint"``: the endpoint states of tau^x_t are first overwritten
        by the subgoal pair at tau^x_t's own level, ``tau_g_in`` = tau^g_t (replacement with the HL
        chain's noisy values), and the mean's endpoints by the pair of tau_g (level t-1, like the
        mean). ``"hl_x0"``: the endpoints of tau^x_t and of the mean are the pairs of ``g0_hat``,
        the HL's clean estimate, and the LL (BHD's) takes no cond vector."""
        d = self.diffusion
        tt = self._t(t, tau_x.shape[0])
        mode = self.cfg.ll_subgoal_input
        if mode == "cond":
            return d.p_mean_variance(self.ll_net()(tau_x, tt, H.subgoal_pairs(tau_g)), tau_x, tt)
        if mode == "hl_x0":
            fix = self._pair_inpaint(g0_hat)
            tau_x = fix(tau_x)
            cond = (H.subgoal_pairs(g0_hat),) if self.ll.embed.cond_dim else ()
            post = d.p_mean_variance(self.ll_net()(tau_x, tt, *cond), tau_x, tt)
            post.mean = fix(post.mean)
            return post
        tau_x = self._pair_inpaint(tau_g_in)(tau_x)
        post = d.p_mean_variance(self.ll_net()(tau_x, tt, H.subgoal_pairs(tau_g)), tau_x, tt)
        # the endpoint outputs carry no loss; the classifier reads the mean with the pair in place
        post.mean = self._pair_inpaint(tau_g)(post.mean)
        return post

    def _pair_inpaint(self, tau_g: Tensor):
        return H.on_device(H.segment_endpoint_condition(tau_g, self.cfg.h), self.device)

    def _finish(self, tau_g: Tensor, tau_x: Tensor) -> Tensor:
        """tau^x_0; with ``"cond+inpaint"`` / ``"hl_x0"`` its endpoints are set to the subgoals tau^g_0,
        the values that condition the last LL step (so the segments join exactly, as in BHD)."""
        if self.cfg.ll_subgoal_input in ("cond+inpaint", "hl_x0"):
            return self._pair_inpaint(tau_g)(tau_x)
        return tau_x

    # -- the plan's start and goal -------------------------------------------------------------
    def use_endpoints(self, s0: Tensor, sg: Tensor):
        """Fix the normalised start s0 [1, 4] and goal sg [1, 4] that the classifier and the
        guidance inpaint; :meth:`plan` calls it at the start of every plan."""
        self._cond_g, self._cond_x = self.conditions(s0, sg)

    def inpaint(self, tau_g: Tensor, tau_x: Tensor) -> Tuple[Tensor, Tensor]:
        """(tau^g [1, K, 4], tau^x [N, h, 6]) with the current plan's start and goal written in,
        as every classifier call sees them (for code that replaces :meth:`log_p_optimal`)."""
        if getattr(self, "_cond_g", None) is None:
            raise RuntimeError("no plan endpoints yet: call use_endpoints(s0, sg) or plan() first")
        return self._cond_g(tau_g), self._cond_x(tau_x)

    # -- the coupled classifier -----------------------------------------------------------------
    def log_p_optimal(self, tau_g: Tensor, tau_x: Tensor, s: int) -> Tensor:
        """log p_phi(O_{1:N} = 1 | tau^g_s, tau^x_s) up to a constant, [1].

        ``"segment"``: sum_i p_phi(g_{s,i}, tau^x_{s,i}, s), Eq. (chd classifier segment), one
        network over the N segments as a batch, each with its subgoal pair (and, with
        ``cls_goal_input``, the plan's goal) as cond.
        ``"trajectory"``: one network over the N segments concatenated, cond = all subgoals.
        The classifier was trained on (subgoals, segments) noised to the same level s."""
        c = self.cfg
        net, unit = self.classifiers[c.classifier], 1.0 / H.reward_scale(c)   # log p(O) = R in steps
        tau_g, tau_x = self.inpaint(tau_g, tau_x)
        if c.classifier == "segment":
            v = net(tau_x, self._t(s, tau_x.shape[0]), H.segment_classifier_cond(tau_g, c.cls_goal_input))
            return unit * v.reshape(-1, c.n_segments).sum(1)
        x = tau_x.reshape(-1, c.n_segments * c.h, TRANSITION_DIM)
        return unit * net(x, self._t(s, x.shape[0]), tau_g.flatten(1))

    def coupled_gradients(self, tau_g: Tensor, tau_x: Tensor, s: int) -> Tuple[Tensor, Tensor, Tensor]:
        """(log p, d log p / d tau^g, d log p / d tau^x) at (tau^g, tau^x), classifier level s.
        The inpainted start and goal get zero gradient (they are overwritten before the net)."""
        with torch.enable_grad():
            g = tau_g.detach().requires_grad_(True)
            x = tau_x.detach().requires_grad_(True)
            v = self.log_p_optimal(g, x, s)
            dg, dx = torch.autograd.grad(v.sum(), (g, x))
        return v.detach(), dg.detach(), dx.detach()

    def guide_hl_async(self, mean_g: Tensor, var_g: Tensor, dlogp_dg: Tensor, t: int) -> Tensor:
        """Eq. (asy classifier 1), asynchronous HL guidance:
        mu_theta_g(tau^g_t, t) + lambda_g Sigma^g_t J^Asy(tau^g_t, mu_theta_x), with
        Eq. (asy classifier 2): J^Asy = sqrt(1 - beta_t) grad_{tau^g} log p_phi(O | tau^g, tau^x)
        at tau^g = tau^g_t, tau^x = mu_theta_x (the chain rule through the forward step)."""
        chain = math.sqrt(1.0 - float(self.diffusion.betas[t]))
        return mean_g + self.cfg.lambda_g * var_g * chain * dlogp_dg

    def guide_ll(self, mean_x: Tensor, var_x: Tensor, dlogp_dx: Tensor) -> Tensor:
        """Eq. (classifier guidance LL): mu_theta_x + lambda_x Sigma^x grad_{tau^x} log p_phi(O | .),
        then the plan's start and goal re-inpainted."""
        return self._cond_x(mean_x + self.cfg.lambda_x * var_x * dlogp_dx)

    def _coupled(self, s: int) -> bool:
        """Whether the coupled (segment / trajectory) classifier guides at classifier level s."""
        c = self.cfg
        if c.classifier not in ("segment", "trajectory") or c.n_guide_steps == 0:
            return False
        if c.lambda_g == 0 and c.lambda_x == 0:
            return False
        return s >= c.t_stopgrad and (c.t_max is None or s <= c.t_max)

    def _hl_guide(self) -> Optional[ValueGuide]:
        """The ``"hl"`` ablation: BHD's HL-only classifier on the HL mean (no LL guidance)."""
        c = self.cfg
        if c.classifier != "hl" or c.lambda_g == 0:
            return None
        net, cond, calls = self.classifiers["hl"], self._cond_g, self._hl_calls
        unit = 1.0 / H.reward_scale(c)

        def value(x, t):
            calls.append(1)          # list.append is atomic: this runs in the HL worker thread
            return unit * net(cond(x), t)

        return ValueGuide(value, scale=c.lambda_g, n_guide_steps=c.n_guide_steps,
                          t_stopgrad=c.t_stopgrad, t_max=c.t_max, condition=cond)

    # -- sampling -------------------------------------------------------------------------------
    @torch.no_grad()
    def plan(self, obs, goal_xy, seed: int = 0, return_frames: bool = False) -> Plan:
        """One CHD plan from ``obs`` (x, y, vx, vy) to ``goal_xy`` with the config's schedule.

        With ``return_frames``: ``subgoal_frames`` [T+1, K, 4] = tau^g_T..tau^g_0, ``frames``
        [T+1, L, 6] (joined segments tau^x_T..tau^x_0) and ``segment_frames`` [T+1, N, h, 6]."""
        c = self.cfg
        s0, sg = self._endpoints(obs, goal_xy)
        # per-plan state read by the round's two halves (so one planner plans one plan at a time)
        self.use_endpoints(s0, sg)
        self._hl_calls = []
        z = self._noise(seed)
        self.hl_net(), self.ll_net()           # trace (once) before any worker thread needs them
        if c.schedule_mode == "async":
            out = self._sample_async(z, return_frames)
        else:
            out = self._sample_sync(z, return_frames)
        return self._plan(*out)

    def _concurrency(self) -> H.Concurrent:
        c = self.cfg
        if self._concurrent is None or (self._concurrent.mode, self._concurrent.intra_op_threads) != \
                (c.parallel, c.intra_op_threads):
            self._concurrent = H.Concurrent(c.parallel, self.device, c.intra_op_threads)
        return self._concurrent

    def _sample_async(self, z: H.Noise, return_frames: bool):
        """Algorithm 2, the reordering of Eq. (chd asy update). Round 1: tau^g_{T-1} from tau^g_T (P^g_T). Rounds 2..T, for
        t = T-1..1 (P^{g,x}_{t-1}): the HL call mu_theta_g(tau^g_t, t) and the LL call
        mu_theta_x(tau^x_{t+1}, g_t, t+1) run concurrently; then the classifier at
        (tau^g_t, mu_theta_x), level t, moves both means (Eqs. asy classifier 1-2 and classifier
        guidance LL); noise; inpaint. Round T+1 (P^x_0): tau^x_0 from tau^x_1 given tau^g_0, with
        LL guidance at level 0. T+1 sequential rounds."""
        c, d, T = self.cfg, self.diffusion, self.diffusion.T
        cond_g, cond_x = self._cond_g, self._cond_x
        hl_guide = self._hl_guide()
        pair = self._concurrency()
        n_cls = 0
        t0 = time.perf_counter()
        with pair.session():
            tau_g, tau_x = cond_g(z.g_T), cond_x(z.x_T)              # tau^g_T, tau^x_T
            frames_g, frames_x = [tau_g], [tau_x]
            # round 1, P^g_T: the initial stagger (no classifier: there is no LL sample yet)
            post_g, mean_g = self.hl_step_mean(tau_g, T, hl_guide)
            g_prev, x0_prev = tau_g, post_g.x0                       # tau^g_{t+1}, x0_theta_g(tau^g_{t+1})
            tau_g = cond_g(d.add_noise(mean_g, post_g.log_var, self._t(T, 1), noise=z.z_g[T]))
            frames_g.append(tau_g)
            for t in range(T - 1, 0, -1):                            # rounds 2..T
                g_t, g_up, x0_up = tau_g, g_prev, x0_prev
                (post_g, mean_g), post_x = pair(lambda: self.hl_step_mean(g_t, t, hl_guide),
                                                lambda: self.ll_step_mean(tau_x, t + 1, g_t, g_up, x0_up))
                g_prev, x0_prev = g_t, post_g.x0
                mean_x = post_x.mean
                if self._coupled(t):
                    var_g, var_x = H.guidance_var(post_g), H.guidance_var(post_x)
                    for _ in range(c.n_guide_steps):
                        _, dg, dx = self.coupled_gradients(g_t, mean_x, t)
                        n_cls += 1
                        if c.lambda_g:
                            mean_g = self.guide_hl_async(mean_g, var_g, dg, t)
                        if c.lambda_x:
                            mean_x = self.guide_ll(mean_x, var_x, dx)
                tau_g = cond_g(d.add_noise(mean_g, post_g.log_var, self._t(t, 1), noise=z.z_g[t]))
                tau_x = cond_x(d.add_noise(mean_x, post_x.log_var, self._t(t + 1, c.n_segments),
                                           noise=z.z_x[t + 1]))
                frames_g.append(tau_g)
                frames_x.append(tau_x)
            # round T+1, P^x_0: the last LL step given tau^g_0
            post_x = self.ll_step_mean(tau_x, 1, tau_g, g_prev, tau_g)
            mean_x = post_x.mean
            if self._coupled(0) and c.lambda_x:
                for _ in range(c.n_guide_steps):
                    _, _, dx = self.coupled_gradients(tau_g, mean_x, 0)
                    n_cls += 1
                    mean_x = self.guide_ll(mean_x, H.guidance_var(post_x), dx)
            tau_x = self._finish(tau_g, cond_x(d.add_noise(mean_x, post_x.log_var, self._t(1, c.n_segments),
                                                           noise=z.z_x[1])))
            frames_x.append(tau_x)
        info = {"rounds": T + 1, "hl_calls": T, "ll_calls": T, "classifier_calls": int(n_cls) + len(self._hl_calls),
                "schedule_mode": "async", "parallel": c.parallel, "seconds": time.perf_counter() - t0}
        if not return_frames:
            frames_g = frames_x = None
        return tau_g, tau_x, info, frames_g, frames_x

    def _sample_sync(self, z: H.Noise, return_frames: bool):
        """The synchronous chain of Eq. (chd classifier guidance) (Eqs. classifier guidance HL /
        LL), kept for comparison: for
        t = T..1, the HL step t -> t-1 guided by the classifier at (tau^g_t, tau^x_t), level t
        (with the same sqrt(1 - beta_t) chain factor as the async form), then the LL step
        t -> t-1 conditioned on tau^g_{t-1} and guided at (tau^g_{t-1}, mu_theta_x), level t-1
        (Eq. classifier guidance LL). 2T sequential rounds."""
        c, d, T = self.cfg, self.diffusion, self.diffusion.T
        cond_g, cond_x = self._cond_g, self._cond_x
        hl_guide = self._hl_guide()
        n_cls = 0
        t0 = time.perf_counter()
        tau_g, tau_x = cond_g(z.g_T), cond_x(z.x_T)
        frames_g, frames_x = [tau_g], [tau_x]
        for t in range(T, 0, -1):
            post_g, mean_g = self.hl_step_mean(tau_g, t, hl_guide)
            if self._coupled(t) and c.lambda_g:
                var_g = H.guidance_var(post_g)
                for _ in range(c.n_guide_steps):
                    _, dg, _ = self.coupled_gradients(tau_g, tau_x, t)
                    n_cls += 1
                    mean_g = self.guide_hl_async(mean_g, var_g, dg, t)
            g_up = tau_g
            tau_g = cond_g(d.add_noise(mean_g, post_g.log_var, self._t(t, 1), noise=z.z_g[t]))
            # "hl_x0": the LL step t reads x0_theta_g(tau^g_t); the last one the final tau^g_0
            post_x = self.ll_step_mean(tau_x, t, tau_g, g_up, tau_g if t == 1 else post_g.x0)
            mean_x = post_x.mean
            if self._coupled(t - 1) and c.lambda_x:
                for _ in range(c.n_guide_steps):
                    _, _, dx = self.coupled_gradients(tau_g, mean_x, t - 1)
                    n_cls += 1
                    mean_x = self.guide_ll(mean_x, H.guidance_var(post_x), dx)
            tau_x = cond_x(d.add_noise(mean_x, post_x.log_var, self._t(t, c.n_segments), noise=z.z_x[t]))
            if t == 1:
                tau_x = self._finish(tau_g, tau_x)
            frames_g.append(tau_g)
            frames_x.append(tau_x)
        info = {"rounds": 2 * T, "hl_calls": T, "ll_calls": T, "classifier_calls": int(n_cls) + len(self._hl_calls),
                "schedule_mode": "sync", "parallel": "serial", "seconds": time.perf_counter() - t0}
        if not return_frames:
            frames_g = frames_x = None
        return tau_g, tau_x, info, frames_g, frames_x

    @classmethod
    def from_checkpoint(cls, cfg: HierConfig, payloads: dict, use_ema: bool = True, device="cpu") -> "CHDPlanner":
        """``payloads``: {"hl": ..., "ll": ..., "classifier-<mode>": ...} checkpoint payloads."""
        hl, ll, classifiers, normalizer = H.modules_from_payloads(cfg, payloads, use_ema)
        return cls(cfg, hl, ll, normalizer, classifiers, payloads, device)


def ll_training_batch(cfg: HierConfig, d, hd: H.HierData, B: int, g: torch.Generator):
    """One batch of L_Diff's LL term: (x0 [B, h, 6], t [B], cond g_{t-1} pair [B, 8], Inpaint).

    The Inpaint overwrites entries of x_t that carry no loss: the plan's clean start / goal, and
    with ``ll_subgoal_input="cond+inpaint"`` both endpoint states, set to the pair at x_t's level.

    Each element is segment i ~ U{0..N-1} of a random L-step window; t ~ U{1..T}; its subgoal
    pair is the window's subgoals (its own endpoint states) noised to level t-1 with noise drawn
    independently of the segment's (the forward processes of the two levels are independent,
    Sec. 3.1). As at sampling time, the plan's start (i = 0: the pair's first half and the
    segment's first state) and goal (i = N-1: second half, last state) stay clean."""
    s = hd.draw_starts(B, g)
    i = torch.randint(0, cfg.n_segments, (B,), generator=g)
    t = torch.randint(1, d.T + 1, (B,), generator=g)
    x0 = hd.segments(s, i)
    pair0 = torch.cat([x0[:, 0, :STATE_DIM], x0[:, -1, :STATE_DIM]], dim=-1)
    keep = torch.zeros_like(pair0, dtype=torch.bool)
    keep[i == 0, :STATE_DIM] = True
    keep[i == cfg.n_segments - 1, STATE_DIM:] = True
    pair_t = torch.where(keep, pair0, d.q_sample(pair0, t - 1, generator=g))       # g_{t-1}: the cond
    mask = torch.zeros_like(x0, dtype=torch.bool)
    values = x0.clone()
    if cfg.ll_subgoal_input == "cond+inpaint":
        # the endpoint states of x_t hold the pair one forward step further, g_t ~ q(g_t | g_{t-1}),
        # as the HL chain's tau^g_t is at sampling time (clean where it is the start / goal)
        pair_in = torch.where(keep, pair0, d.q_step(pair_t, t, generator=g))
        mask[:, 0, :STATE_DIM] = True
        mask[:, -1, :STATE_DIM] = True
        values[:, 0, :STATE_DIM] = pair_in[:, :STATE_DIM]
        values[:, -1, :STATE_DIM] = pair_in[:, STATE_DIM:]
    else:
        mask[i == 0, 0, :STATE_DIM] = True
        mask[i == cfg.n_segments - 1, -1, :STATE_DIM] = True
    return x0, t, pair_t, H.Inpaint(mask, values)


def _train_ll(cfg: HierConfig, progress: bool = True) -> dict:
    """CHD's LL: eps/x0_theta_x(g_{t-1,i}, tau^x_{t,i}, t), the LL term of L_Diff
    (Eq. CHD diff parameterization loss), ``ll_batch_size`` segments per step."""
    if cfg.ll_conditioning.startswith("inpaint"):   # "hl_x0": BHD's LL recipe
        from chdlite.planners import bhd
        return bhd._train_ll(cfg, progress)
    hd = H.HierData(cfg)
    gen = seed_everything(cfg.seed)
    _, ll, d = build(cfg)

    def loss_fn(step, g):
        x0, t, pair_t, cond = ll_training_batch(cfg, d, hd, cfg.ll_batch_size, g)
        loss = d.training_loss(lambda x, tt: ll(x, tt, pair_t), x0, generator=g, condition=cond, t=t)
        return {"loss_x": loss}

    res = fit({"ll": ll}, loss_fn, steps=cfg.train_steps, lr=cfg.lr, generator=gen, ema_decay=cfg.ema_decay,
              desc=f"train {cfg.name} LL", progress=progress, lr_warmup=cfg.lr_warmup,
              snapshot_every=cfg.snapshot_every)
    return dict(modules=res.modules, ema=res.ema, extra=H._extra(hd, res), snapshots=res.snapshots)


def train(cfg: HierConfig, retrain: bool = False, progress: bool = True) -> CHDPlanner:
    """Train (or load from the cache) the HL, the LL and the classifier of a CHD config
    (Algorithm 1, each component with its own loss and checkpoint)."""
    if cfg.kind != "chd":
        raise ValueError(f"chd.train needs a config of kind 'chd', got {cfg.kind!r}")
    payloads = H.load_payloads(cfg, "chd-ll", lambda: _train_ll(cfg, progress), retrain, progress)
    return CHDPlanner.from_checkpoint(cfg, payloads)


# ----------------------------------------------------------------------------- diagnostics
@torch.no_grad()
def cond_reliance(planner: CHDPlanner, levels=None, n: int = 256, seed: int = 0) -> dict:
    """Which input the LL believes about a segment's end: its own noisy states or its subgoal pair.

    For each level t, segment inputs are built as in training (``ll_training_batch``) but with the
    cond pair taken from ANOTHER window B while tau^x_t comes from window A. With A's end e_A
    and B's end e_B (inner segment endpoints, normalised x, y) and the LL's predicted clean end
    e_hat, the reliance is the projection
        alpha_t = <e_hat - e_A, e_B - e_A> / |e_B - e_A|^2,
    0 if the LL follows its own states, 1 if it follows the subgoal pair. Returns
    {"levels": [...], "alpha": [...] (median over segments), "end_error": [...] (median
    |e_hat - e_A| with the matching pair, in normalised units)}. Only for the ``"cond"`` LL."""
    c, d = planner.cfg, planner.diffusion
    if c.ll_subgoal_input != "cond":
        raise ValueError(f"cond_reliance measures the 'cond' LL; this planner's LL reads {c.ll_subgoal_input!r}")
    hd = H.HierData(c)
    levels = list(range(1, d.T + 1, 3)) if levels is None else [int(v) for v in levels]
    g = torch.Generator().manual_seed(seed)
    out = {"levels": levels, "alpha": [], "end_error": []}
    for t in levels:
        if not 1 <= t <= d.T:
            raise ValueError(f"LL levels are 1..{d.T}, got {t}")
        s = hd.draw_starts(n, g)
        i = torch.randint(0, c.n_segments - 1, (n,), generator=g)       # the end is an inner subgoal
        xa = hd.segments(s, i)
        xb = hd.segments(hd.draw_starts(n, g), i)
        tt = torch.full((n,), t)
        x_t = d.q_sample(xa, tt, generator=g)
        start_clean = i == 0                                             # the plan's start stays clean
        x_t[start_clean, 0, :STATE_DIM] = xa[start_clean, 0, :STATE_DIM]
        pair = lambda x: torch.cat([x[:, 0, :STATE_DIM], x[:, -1, :STATE_DIM]], -1)
        noise = torch.randn(n, 2 * STATE_DIM, generator=g)
        pa, pb = (d.q_sample(pair(x), tt - 1, noise=noise) for x in (xa, xb))
        x0_of = lambda cond: d.p_mean_variance(planner.ll(x_t, tt, cond), x_t, tt).x0[:, -1, :2]
        e_a, e_b = xa[:, -1, :2], xb[:, -1, :2]
        e_hat = x0_of(pb)
        v = e_b - e_a
        ok = v.norm(dim=-1) > 0.1                                        # windows that end apart
        alpha = ((e_hat - e_a) * v).sum(-1)[ok] / (v * v).sum(-1)[ok]
        out["alpha"].append(float(alpha.median()))
        out["end_error"].append(float((x0_of(pa) - e_a).norm(dim=-1).median()))
    return out


@torch.no_grad()
def subgoal_adherence(planner: CHDPlanner, n: int = 64, seed: int = 0, chain: str = "clean") -> dict:
    """Run the LL chain ALONE between given demonstration subgoals and measure whether the
    segments meet them: the subgoal chain is teacher-forced, either the clean tau^g_0 at every
    level (``chain="clean"``) or a genuine forward-noised chain tau^g_0 -> tau^g_T
    (``"forward"``, the marginals the LL was trained on).

    Returns ``{"end_error": [n, N-1] distance (env units) of each inner segment end from its
    subgoal, "junction_gap": [n, N-1] distance between segment i's last and segment i+1's
    first state}``. For the inpainting LLs ("hl_x0" / "cond+inpaint") the inner endpoints are
    written in, so use it for the ``"cond"`` LL."""
    c, d = planner.cfg, planner.diffusion
    if chain not in ("clean", "forward"):
        raise ValueError(f"chain must be 'clean' or 'forward', got {chain!r}")
    if c.ll_subgoal_input != "cond":
        raise ValueError(f"subgoal_adherence measures the 'cond' LL; this planner's LL reads {c.ll_subgoal_input!r}")
    hd = H.HierData(c)
    g = torch.Generator().manual_seed(seed)
    g0 = hd.windows(hd.draw_starts(n, g))[:, hd.sub_index, :STATE_DIM]
    levels = [g0]
    for t in range(1, d.T + 1):
        levels.append(d.q_step(levels[-1], t, generator=g) if chain == "forward" else g0)
    N, h = c.n_segments, c.h
    cond_g = H.subgoal_condition(g0[:, 0], g0[:, -1], c.n_subgoals)
    cond_x = H.plan_endpoint_condition(g0[:, 0], g0[:, -1], N, h)
    x = cond_x(torch.randn(n * N, h, TRANSITION_DIM, generator=g))
    for t in range(d.T, 0, -1):
        tt = torch.full((n * N,), t)
        post = d.p_mean_variance(planner.ll(x, tt, H.subgoal_pairs(cond_g(levels[t - 1]))), x, tt)
        x = cond_x(d.add_noise(post.mean, post.log_var, tt, generator=g))
    xs = torch.as_tensor(planner.normalizer.unnormalize(x.reshape(n, N, h, TRANSITION_DIM).numpy()))
    sub = torch.as_tensor(planner.states.unnormalize(g0.numpy()))
    return {"end_error": (xs[:, :-1, -1, :2] - sub[:, 1:-1, :2]).norm(dim=-1).numpy(),
            "junction_gap": (xs[:, :-1, -1, :2] - xs[:, 1:, 0, :2]).norm(dim=-1).numpy()}
