"""The Transformer baseline of the kitchen (App. E.2): a small GPT-style decoder, greedy to [EOS].

The paper fine-tunes Hugging Face's pretrained "gpt2"; pretrained weights cannot be fetched on
this machine (no network at run time), so this is the same architecture family trained from
scratch on the demonstrations: a causal Transformer over the kitchen's word tokens.

One demonstration is one sequence::

    [BOS] s_0 (28 tokens) [SEP] s_goal (28 tokens) [SEP] m_1 t_1 m_2 t_2 ... [EOS]

and the loss is next-token cross-entropy on the action part and the final [EOS] only (the
states are given, never predicted). Planning feeds the prompt and appends the most likely token
until [EOS] or the episode's cap of actions; it never looks at the simulator, so an
autoregressive loop (a repetition trap, ``kitchen_eval.repetition_trap``) runs to the cap.

================  ===============  ==========================================
Method            Shape            Meaning
================  ===============  ==========================================
``plan(p)``       Problem          -> action tokens [L, 2] (L <= episode cap)
``plan_batch``    list of B        -> list of B such arrays, decoded together
================  ===============  ==========================================
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List

import numpy as np
import torch
from torch import nn

from chdlite.configs import resolve_budget
from chdlite.envs import kitchen_domain as kd
from chdlite.envs.kitchen import SETTINGS, Problem, check_setting
from chdlite.kitchen_data import kitchen_dataset
from chdlite.training import cached, fit, seed_everything

BOS, SEP, EOS = (kd.TOKEN_ID[w] for w in ("[BOS]", "[SEP]", "[EOS]"))
PROMPT = 1 + 2 * kd.N_ROWS + 1 + 2 * kd.N_ROWS + 1          # 59 tokens


@dataclass(frozen=True)
class TransformerConfig:
    """A kitchen Transformer: its setting, data and network (``for_budget`` gives the two budgets)."""
    difficulty: str = "easy"
    task: str = "single"
    n_demos: int = 2000
    data_seed: int = 0
    d_model: int = 64
    n_layers: int = 2
    n_heads: int = 4
    dropout: float = 0.0          # > 0 sends CPU attention down a path five times slower
    batch_size: int = 32
    lr: float = 1e-3
    lr_warmup: int = 200
    train_steps: int = 2000
    seed: int = 0

    def __post_init__(self):
        check_setting(self.difficulty, self.task)
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} must be divisible by n_heads {self.n_heads}")

    @classmethod
    def for_budget(cls, difficulty: str, task: str, budget=None) -> "TransformerConfig":
        """``default``: 2k demonstrations, 2 layers of width 64, 2000 steps; ``full``: the paper's
        10k demonstrations and a gpt2-sized depth (12 layers of 768 would be gpt2 itself; 6 of 256
        is what we run when a GPU is lent)."""
        if resolve_budget(budget) == "full":
            return cls(difficulty, task, n_demos=10000, d_model=256, n_layers=6, n_heads=8, train_steps=30000)
        return cls(difficulty, task)

    @property
    def max_len(self) -> int:
        return PROMPT + 2 * SETTINGS[self.difficulty]["episode_steps"] + 1


def prompt_tokens(problem: Problem) -> np.ndarray:
    """[BOS] s_0 [SEP] s_goal [SEP] as token ids (59,)."""
    s0 = kd.state_tokens(np.array(problem.initial)).ravel()
    sg = kd.state_tokens(np.array(problem.goal)).ravel()
    return np.concatenate([[BOS], s0, [SEP], sg, [SEP]]).astype(np.int64)


class GPT(nn.Module):
    """Token and position embeddings, pre-norm causal self-attention blocks, a linear head."""

    def __init__(self, cfg: TransformerConfig):
        super().__init__()
        self.tok = nn.Embedding(len(kd.VOCAB), cfg.d_model)
        self.pos = nn.Embedding(cfg.max_len, cfg.d_model)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, 4 * cfg.d_model, cfg.dropout,
                                           batch_first=True, norm_first=True, activation="gelu")
        self.blocks = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.d_model)
        self.head = nn.Linear(cfg.d_model, len(kd.VOCAB))

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        """ids [B, L] -> logits [B, L, V] for the next token at every position."""
        L = ids.shape[1]
        x = self.tok(ids) + self.pos(torch.arange(L, device=ids.device))[None]
        mask = nn.Transformer.generate_square_subsequent_mask(L, device=ids.device)
        return self.head(self.norm(self.blocks(x, mask=mask, is_causal=True)))


def training_sequences(cfg: TransformerConfig):
    """(ids [n, max_len], loss mask [n, max_len]) from the setting's demonstrations; the mask is
    True where the *target* (the next token) is an action token or the final [EOS]."""
    data = kitchen_dataset(cfg.difficulty, cfg.task, cfg.n_demos, cfg.data_seed)
    ids = np.full((cfg.n_demos, cfg.max_len), kd.PAD_ID, dtype=np.int64)
    mask = np.zeros((cfg.n_demos, cfg.max_len), dtype=bool)
    for k, d in enumerate(data.demos):
        seq = np.concatenate([prompt_tokens(d.problem), d.actions.ravel(), [EOS]])
        ids[k, : len(seq)] = seq
        mask[k, PROMPT - 1: len(seq) - 1] = True           # position i predicts token i + 1
    return torch.as_tensor(ids), torch.as_tensor(mask)


def _train(cfg: TransformerConfig, progress: bool) -> dict:
    ids, mask = training_sequences(cfg)
    gen = seed_everything(cfg.seed)
    net = GPT(cfg)
    lengths = mask.sum(1) + PROMPT + 1

    def loss_fn(step, g):
        b = torch.randint(len(ids), (cfg.batch_size,), generator=g)
        L = int(lengths[b].max())
        x, m = ids[b, :L], mask[b, :L]
        logits = net(x[:, :-1])
        loss = nn.functional.cross_entropy(logits[m[:, :-1]], x[:, 1:][m[:, :-1]])
        return {"loss": loss}

    res = fit({"gpt": net}, loss_fn, steps=cfg.train_steps, lr=cfg.lr, generator=gen, grad_clip=1.0,
              desc=f"train kitchen Transformer {cfg.difficulty}/{cfg.task}", progress=progress,
              lr_warmup=cfg.lr_warmup)
    extra = {"history": res.history, "train_seconds": res.seconds, "train_threads": res.threads}
    return dict(modules=res.modules, ema=res.ema, extra=extra, snapshots=res.snapshots)


class TransformerPlanner:
    """Greedy autoregressive planning with a trained :class:`GPT` (see the module docstring)."""

    kind = "transformer"

    def __init__(self, cfg: TransformerConfig, net: GPT, payload=None):
        self.cfg, self.net, self.payload = cfg, net.eval(), payload or {}
        self.n_demos, self.data_seed = cfg.n_demos, cfg.data_seed       # the problems it was trained on

    @classmethod
    def train(cls, cfg: TransformerConfig, retrain: bool = False, progress: bool = True) -> "TransformerPlanner":
        payload = cached("kitchen-transformer", cfg, lambda: _train(cfg, progress), retrain=retrain)
        net = GPT(cfg)
        net.load_state_dict(payload["ema"]["gpt"])
        return cls(cfg, net, payload)

    @torch.no_grad()
    def plan_batch(self, problems: List[Problem]) -> List[np.ndarray]:
        """Decode the plans of ``problems`` together, greedily, each until its [EOS] or the cap."""
        if not problems or not all(isinstance(p, Problem) for p in problems):
            raise ValueError("plan_batch takes a non-empty list of kitchen Problems")
        cap = 2 * SETTINGS[self.cfg.difficulty]["episode_steps"]
        seq = torch.as_tensor(np.stack([prompt_tokens(p) for p in problems]))
        done = torch.zeros(len(problems), dtype=torch.bool)
        for _ in range(cap):
            nxt = self.net(seq)[:, -1].argmax(-1)
            nxt = torch.where(done, torch.full_like(nxt, kd.PAD_ID), nxt)
            seq = torch.cat([seq, nxt[:, None]], dim=1)
            done |= nxt == EOS
            if done.all():
                break
        out = []
        for row in seq[:, PROMPT:].numpy():
            stop = np.flatnonzero(np.isin(row, (EOS, kd.PAD_ID)))
            body = row[: stop[0]] if len(stop) else row
            if len(body) % 2:                      # [EOS] in a target slot: the action is cut
                body = np.concatenate([body, [EOS]])
            out.append(body.reshape(-1, 2).astype(np.int64))
        return out

    def plan(self, problem: Problem) -> np.ndarray:
        return self.plan_batch([problem])[0]
