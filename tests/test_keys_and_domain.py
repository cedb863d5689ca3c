"""Derived cache keys (every hierarchical config field is a sampling field, a label or part of a
key) and the domain's refusal of plan requests it cannot plan."""
import dataclasses

import numpy as np
import pytest
import torch

import chdlite
from chdlite import configs
from chdlite.hier_configs import HierConfig
from chdlite.windows import Normalizer
from chdlite.domain import MazeDomain
from chdlite.planners import bhd, chd, diffuser, jdm

COMPONENTS = ("hl", "ll", "classifier")


def _other_value(cfg, name):
    """A different valid value for field ``name`` of ``cfg``."""
    v = getattr(cfg, name)
    special = {"kind": "bhd" if v == "chd" else "chd", "predict": "eps" if v == "x0" else "x0",
               "schedule": "linear" if v == "cosine" else "cosine",
               "ll_subgoal_input": "cond" if v != "cond" else "cond+inpaint",
               "classifier": "none" if v != "none" else "hl", "schedule_mode": "sync" if v == "async" else "async",
               "parallel": "serial" if v == "threads" else "threads", "t_max": None if v is not None else 3,
               "intra_op_threads": 1 if v is None else None, "segment_reward": "subgoal" if v == "goal" else "goal",
               "hl_lr_schedule": "cosine" if v == "constant" else "constant"}
    if name == "data":
        return dataclasses.replace(v, seed=v.seed + 1)
    if name == "hl_noise_scale":                      # alpha lives in [0, 1]
        return 0.5 if v != 0.5 else 1.0
    if name == "hl_ema_decay":                        # None means "the shared value"
        return 0.999 if v is None else None
    if name in ("hl_lr", "hl_train_steps"):           # None means "the shared value"
        shared = cfg.lr if name == "hl_lr" else cfg.train_steps
        return None if v is not None else shared * 3
    if name in special:
        return special[name]
    if isinstance(v, bool):
        return not v
    if isinstance(v, tuple):
        return v + (8,)
    return v + 1 if isinstance(v, int) else v * 2 + 0.1


def _keys(cfg):
    return {c: cfg.key(c, "segment" if c == "classifier" else None) for c in COMPONENTS}


def test_every_field_is_sampling_label_or_model():
    names = {f.name for f in dataclasses.fields(HierConfig)}
    kinds = set(HierConfig.SAMPLING_FIELDS) | set(HierConfig.LABEL_FIELDS) | set(HierConfig.MODEL_FIELDS)
    assert names == kinds, f"fields with no role: {sorted(names - kinds)}"
    assert not set(HierConfig.SAMPLING_FIELDS) & set(HierConfig.MODEL_FIELDS)


@pytest.mark.parametrize("kind", ["chd", "bhd"])
def test_each_model_field_changes_a_key_and_each_sampling_field_none(kind):
    base = dataclasses.replace(configs.get("chd-umaze"), kind=kind, classifier="hl" if kind == "bhd" else "segment",
                               ll_subgoal_input="cond", ll_cond_dropout=0.1 if kind == "chd" else 0.0)
    before = _keys(base)
    # BHD's inpainting LL reads no noisy pair: no dropout, so no classifier-free guidance either
    invalid = {"ll_cond_dropout", "ll_guidance_weight"} if kind == "bhd" else set()
    for name in HierConfig.MODEL_FIELDS:
        if name in invalid:
            with pytest.raises(ValueError, match="ll_cond_dropout"):
                dataclasses.replace(base, **{name: _other_value(base, name)})
            continue
        # BHD guides with the HL classifier only, and its LL takes no dropout
        extra = {"classifier": "hl", "ll_cond_dropout": 0.0} if name == "kind" else {}
        if name == "cls_mismatch":
            extra = {"segment_reward": "subgoal"}     # mismatched pairs are scored with App. D.4's reward
        other = dataclasses.replace(base, **{name: _other_value(base, name)}, **extra)
        after = _keys(other)
        changed = [c for c in COMPONENTS if after[c] != before[c]]
        meta = HierConfig.__dataclass_fields__[name].metadata
        if (name == "ll_endpoint_cond" and kind == "chd") or (name == "ll_subgoal_input" and kind == "bhd"):
            # the noisy-pair LL always reads the pair as its cond vector; BHD ignores ll_subgoal_input
            assert changed == [], (name, changed)
            continue
        if name == "kind":
            assert changed == ["ll"], (name, changed)           # the HL and the classifiers are shared
            continue
        assert set(changed) == set(meta["key"]), (name, changed, meta["key"])
    for name in HierConfig.SAMPLING_FIELDS:
        if (kind == "bhd" and name == "classifier") or name in invalid:
            continue
        other = dataclasses.replace(base, **{name: _other_value(base, name)})
        assert _keys(other)["hl"] == before["hl"] and _keys(other)["ll"] == before["ll"], name


def test_hl_lr_and_steps_replace_the_shared_ones_in_the_hl_key_only():
    cfg = configs.get("bhd-umaze")
    same = dataclasses.replace(cfg, hl_lr=cfg.lr, hl_train_steps=cfg.train_steps)
    assert same.key("hl") == cfg.key("hl")          # the same HL training: the same cached model
    own = dataclasses.replace(cfg, hl_lr=3e-3, hl_train_steps=5000)
    assert own.hl_optimisation == (3e-3, 5000) and cfg.hl_optimisation == (cfg.lr, cfg.train_steps)
    assert own.key("hl")["lr"] == 3e-3 and own.key("hl")["train_steps"] == 5000
    assert own.key("ll") == cfg.key("ll") and own.key("classifier") == cfg.key("classifier")
    # a schedule other than the constant one names another HL, and only an HL
    cos = dataclasses.replace(cfg, hl_lr_schedule="cosine")
    assert cos.key("hl") != cfg.key("hl") and "lr_schedule" not in cfg.key("hl")
    assert cos.key("ll") == cfg.key("ll") and cos.key("classifier", "hl") == cfg.key("classifier", "hl")
    # the HL's own EMA decay: equal to the shared one, the same model; another, another HL only
    assert dataclasses.replace(cfg, hl_ema_decay=cfg.ema_decay).key("hl") == cfg.key("hl")
    slow = dataclasses.replace(cfg, hl_ema_decay=0.9995)
    assert slow.key("hl")["ema_decay"] == 0.9995 and slow.hl_ema == 0.9995 and cfg.hl_ema == cfg.ema_decay
    assert slow.key("ll") == cfg.key("ll") and slow.key("classifier", "hl") == cfg.key("classifier", "hl")
    for bad in ({"hl_lr": 0.0}, {"hl_lr": float("nan")}, {"hl_train_steps": 0}, {"hl_train_steps": 2.5},
                {"hl_lr_schedule": "linear"}, {"hl_ema_decay": 1.0}, {"hl_ema_decay": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            dataclasses.replace(cfg, **bad)


def test_ll_endpoint_cond_enters_the_inpainting_lls_key():
    cfg = configs.get("bhd-umaze")
    assert cfg.ll_input == "inpaint" and cfg.ll_cond_vector
    off = dataclasses.replace(cfg, ll_endpoint_cond=False)
    assert off.key("ll") != cfg.key("ll") and not off.ll_cond_vector
    # BHD's LL and CHD's "hl_x0" LL are one model
    assert configs.get("chd-umaze").key("ll") == cfg.key("ll")


def test_keys_are_plain_and_name_no_sampling_field():
    cfg = configs.get("chd-umaze")
    for c in COMPONENTS:
        key = cfg.key(c, "segment")
        assert not set(key) & set(HierConfig.SAMPLING_FIELDS)
    assert cfg.key("classifier", "none") is None
    with pytest.raises(ValueError, match="component"):
        cfg.key("critic")
    with pytest.raises(ValueError, match="classifier mode"):
        cfg.key("classifier", "segmentwise")


# ------------------------------------------------------------------------------ refused endpoints
NORM = Normalizer(mins=[-3.0, -3.0, -5.0, -5.0, -1.0, -1.0], maxs=[3.0, 3.0, 5.0, 5.0, 1.0, 1.0])
FREE_START, FREE_GOAL = np.array([-1.0, -1.0, 0.0, 0.0]), np.array([-1.0, 1.0])   # U-maze cells (3, 1), (1, 1)


def test_domain_accepts_free_cells_and_normalises():
    dom = MazeDomain("umaze", NORM)
    s0, sg = dom.endpoints(FREE_START, FREE_GOAL)
    assert s0.shape == (1, 4) and sg.shape == (1, 4) and s0.dtype == torch.float32
    np.testing.assert_allclose(dom.decode_states(sg)[0], [-1.0, 1.0, 0.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("obs, goal, match", [
    (FREE_START, np.array([0.0, 0.0]), r"goal_xy \[0.0, 0.0\] lies inside the wall cell \(2, 2\)"),
    (FREE_START, np.array([50.0, 50.0]), r"goal_xy \[50.0, 50.0\] lies outside the umaze maze.*x in \[-2.5, 2.5\]"),
    (np.array([0.0, -0.4, 0.0, 0.0]), FREE_GOAL, r"start position obs\[:2\] \[0.0, -0.4\] lies inside the wall"),
    (np.array([-9.0, 0.0, 0.0, 0.0]), FREE_GOAL, r"start position .* outside"),
    (FREE_START, np.array([np.inf, 0.0]), "goal_xy must be a finite"),
    (np.array([np.nan, 0.0, 0.0, 0.0]), FREE_GOAL, "obs must be a finite"),
])
def test_domain_refuses_what_cannot_be_planned(obs, goal, match):
    with pytest.raises(ValueError, match=match):
        MazeDomain("umaze", NORM).endpoints(obs, goal)


@pytest.fixture(scope="module")
def untrained_planners():
    """One planner of each kind with untrained networks (the endpoint check runs before any net)."""
    torch.manual_seed(0)
    tiny = dict(n_diffusion_steps=4, n_subgoals=3, h=8, hl_dim=8, ll_dim=8, ll_dim_mults=(1, 2), cls_dim=8,
                cls_dim_mults=(1, 2), cls_hidden=16)
    out = {}
    cfg = configs.get("diffuser-umaze", n_diffusion_steps=4, horizon=16, dim=8, dim_mults=(1, 2))
    out["diffuser"] = diffuser.DiffuserPlanner(cfg, *diffuser.build(cfg), NORM)
    cfg = configs.get("jdm-umaze", n_diffusion_steps=4, horizon=16, dim=8, dim_mults=(1, 2), n_subgoals=3)
    hl, ll, d = jdm.build(cfg)
    out["jdm"] = jdm.JDMPlanner(cfg, hl, ll, d, NORM)
    for kind, mod, cls in (("bhd", bhd, bhd.BHDPlanner), ("chd", chd, chd.CHDPlanner)):
        cfg = configs.get(f"{kind}-umaze", classifier="none", **tiny)
        hl, ll, _ = mod.build(cfg)
        out[kind] = cls(cfg, hl, ll, NORM)
    return out


@pytest.mark.parametrize("kind", ["diffuser", "jdm", "bhd", "chd"])
def test_every_planner_refuses_bad_endpoints(untrained_planners, kind):
    planner = untrained_planners[kind]
    assert planner.plan(FREE_START, FREE_GOAL, seed=0).states.shape[1] == 4
    with pytest.raises(ValueError, match="inside the wall cell"):
        planner.plan(FREE_START, np.array([0.0, 0.0]))
    with pytest.raises(ValueError, match="outside the umaze maze"):
        planner.plan(FREE_START, np.array([50.0, 50.0]))
    with pytest.raises(ValueError, match="finite"):
        planner.plan(FREE_START, np.array([np.nan, 1.0]))
    with pytest.raises(ValueError, match="start position"):
        planner.plan(np.array([0.0, 0.0, 0.0, 0.0]), FREE_GOAL)


def test_the_flat_planner_moves_to_a_device_and_plans_the_same(untrained_planners):
    p = untrained_planners["diffuser"]
    before = p.plan(FREE_START, FREE_GOAL, seed=2).states
    assert p.to("cpu") is p and p.device == torch.device("cpu")
    assert np.array_equal(p.plan(FREE_START, FREE_GOAL, seed=2).states, before)
