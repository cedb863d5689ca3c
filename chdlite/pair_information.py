"""How much should the paper's LL listen to its noisy subgoal pair? The exact-posterior argument.

    python -m chdlite.pair_information --maze umaze

The paper's LL of round t reads its segment tau^x_t (every state at level t) and the HL's noisy
pair g_{t-1} (App. D.1). Trained with L_Diff, the x0-predicting LL approaches the posterior mean
E[x0 | tau^x_t, g_{t-1}]. Under a Gaussian model of the clean segments (the demonstrations'
own mean and covariance over all h x 6 entries), that posterior is exact linear algebra:

    observations  o = H x0 + n,   H = [sqrt(abar_t) I ; sqrt(abar_{t-1}) P],
                  n ~ N(0, diag((1 - abar_t) I, (1 - abar_{t-1}) I)),
    E[x0 | o]     = mu + Sigma H^T (H Sigma H^T + R)^-1 (o - H mu)            (Kalman gain)

where P picks the segment's first and last state (the pair). Two numbers per level t say what
the pair adds to the segment's own noisy states, for the (x, y) of the segment's last state e:

* ``alpha``: the Bayes-optimal version of :func:`chdlite.diagnostics.cond_reliance`. Swap the
  pair for another window's (same noise): the estimate of e moves towards the other window's
  end by alpha = sqrt(abar_{t-1}) tr(K_e,pair Sigma_pair,e) / tr(Sigma_e,e), 0 = ignore the
  pair, 1 = follow it.
* ``variance_share``: 1 - tr Var(e | tau^x_t, g_{t-1}) / tr Var(e | tau^x_t), the share of the
  remaining uncertainty about e that the pair removes.

The model is linear-Gaussian, the demonstrations are not; it is the best *linear* LL, a
reference for the size of the effect, not a bound on a network.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from chdlite.diffusion import GaussianDiffusion
from chdlite.domain import STATE_DIM, TRANSITION_DIM
from chdlite.hierarchical_data import HierData


def segment_moments(hd: HierData, n: int = 20_000, seed: int = 0):
    """Mean [D] and covariance [D, D] of normalised inner-subgoal segments, flattened to
    D = h * 6 (the LL's x0), from ``n`` segments of the demonstration windows."""
    g = torch.Generator().manual_seed(seed)
    s = hd.draw_starts(n, g)
    i = torch.randint(0, hd.N - 1, (n,), generator=g) if hd.N > 1 else torch.zeros(n, dtype=torch.long)
    x = hd.segments(s, i).reshape(n, -1).double().numpy()
    return x.mean(0), np.cov(x, rowvar=False)


def pair_selector(h: int) -> np.ndarray:
    """P [8, h * 6]: picks the (x, y, vx, vy) of the segment's first and last state."""
    P = np.zeros((2 * STATE_DIM, h * TRANSITION_DIM))
    for k in range(STATE_DIM):
        P[k, k] = 1.0
        P[STATE_DIM + k, (h - 1) * TRANSITION_DIM + k] = 1.0
    return P


def pair_information(sigma: np.ndarray, h: int, abar_t: float, abar_prev: float) -> dict:
    """``alpha`` and ``variance_share`` (module docstring) for one level, given the clean
    segment covariance ``sigma`` [h * 6, h * 6] and the schedule's abar_t and abar_{t-1}."""
    D = h * TRANSITION_DIM
    if sigma.shape != (D, D):
        raise ValueError(f"sigma must be [{D}, {D}] for h = {h}, got {list(sigma.shape)}")
    if not (0.0 < abar_t < 1.0 and 0.0 < abar_prev <= 1.0):
        raise ValueError(f"need 0 < abar_t < 1 and 0 < abar_(t-1) <= 1, got {abar_t}, {abar_prev}")
    P = pair_selector(h)
    e = (h - 1) * TRANSITION_DIM + np.arange(2)                # the last state's (x, y)
    # abar_{t-1} = 1 (t = 1) gives a noise-free pair; a tiny floor keeps R invertible
    r_pair = max(1.0 - abar_prev, 1e-9)
    H_own = np.sqrt(abar_t) * np.eye(D)
    R_own = (1.0 - abar_t) * np.eye(D)
    H = np.vstack([H_own, np.sqrt(abar_prev) * P])
    R = np.diag(np.concatenate([np.full(D, 1.0 - abar_t), np.full(P.shape[0], r_pair)]))
    K = sigma @ H.T @ np.linalg.inv(H @ sigma @ H.T + R)         # [D, D + 8]
    K_e_pair = K[e][:, D:]                                       # [2, 8]
    sigma_pair_e = (P @ sigma)[:, e]                             # Cov(pair, e) [8, 2]
    alpha = np.sqrt(abar_prev) * np.trace(K_e_pair @ sigma_pair_e) / np.trace(sigma[np.ix_(e, e)])
    post_both = sigma - K @ H @ sigma
    K_own = sigma @ H_own.T @ np.linalg.inv(H_own @ sigma @ H_own.T + R_own)
    post_own = sigma - K_own @ H_own @ sigma
    share = 1.0 - np.trace(post_both[np.ix_(e, e)]) / np.trace(post_own[np.ix_(e, e)])
    return {"alpha": float(alpha), "variance_share": float(share),
            "end_sd_own": float(np.sqrt(np.trace(post_own[np.ix_(e, e)]) / 2)),
            "end_sd_with_pair": float(np.sqrt(np.trace(post_both[np.ix_(e, e)]) / 2))}


def bayes_reliance(cfg, levels: Optional[Sequence[int]] = None, n: int = 20_000, seed: int = 0) -> dict:
    """:func:`pair_information` at every level of ``levels`` (default 1, 4, 7, ..., T) for the
    config's demonstrations and schedule: {"levels", "alpha", "variance_share", "end_sd_own",
    "end_sd_with_pair"} (lists)."""
    d = GaussianDiffusion.for_config(cfg)
    hd = HierData(cfg)
    _, sigma = segment_moments(hd, n, seed)
    levels = list(range(1, d.T + 1, 3)) if levels is None else [int(v) for v in levels]
    out = {"levels": levels, "alpha": [], "variance_share": [], "end_sd_own": [], "end_sd_with_pair": []}
    abar = d.alphas_cumprod.double().numpy()
    for t in levels:
        if not 1 <= t <= d.T:
            raise ValueError(f"LL levels are 1..{d.T}, got {t}")
        r = pair_information(sigma, cfg.h, float(abar[t]), float(abar[t - 1]))
        for k, v in r.items():
            out[k].append(v)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    import chdlite
    from chdlite import configs
    from chdlite.diagnostics import cond_reliance
    from chdlite.records import REPO_ROOT, git_state, write_json_atomic

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maze", default="umaze", choices=["umaze", "medium", "large"])
    ap.add_argument("--budget", default="default", choices=["default", "full"])
    ap.add_argument("--out", default=None, help="default: results/pair-information-<budget>-<maze>.json")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = configs.get(f"chd-{a.maze}", a.budget, ll_subgoal_input="cond", classifier="none")
    bayes = bayes_reliance(cfg, levels=range(1, cfg.n_diffusion_steps + 1))
    measured = cond_reliance(chdlite.train(cfg, progress=False), levels=bayes["levels"])
    commit, dirty = git_state()
    res = {"maze": a.maze, "budget": a.budget, "commit": commit, "dirty": dirty, "h": cfg.h,
           "T": cfg.n_diffusion_steps, "schedule": cfg.schedule, "bayes": bayes, "measured": measured}
    out = Path(a.out) if a.out else REPO_ROOT / "results" / f"pair-information-{a.budget}-{a.maze}.json"
    write_json_atomic(out, res)
    print(f"{'t':>3s} {'Bayes alpha':>12s} {'measured alpha':>15s} {'variance share':>15s}")
    for k, t in enumerate(bayes["levels"]):
        print(f"{t:3d} {bayes['alpha'][k]:12.3f} {measured['alpha'][k]:15.3f} {bayes['variance_share'][k]:15.3f}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
