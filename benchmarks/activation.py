"""The U-Net's activation: ``chdlite.nets.Mish`` against ``torch.nn.Mish``, and what it does to a step.

    python benchmarks/activation.py                    # one thread, the U-maze Diffuser's shapes
    python benchmarks/activation.py --threads 2 --repeats 50

Two tables: forward and forward + backward of the activation alone on the tensor shapes a
U-maze Diffuser training batch has at its three U-Net levels (and one shape of a plan's batch of
one, where ``nets.Mish`` uses torch's kernel itself), and one optimizer step of that
whole network (``configs.get("diffuser-umaze")``, untrained weights, a random batch) with either
activation. Medians of ``--repeats`` after ``--warmup``, the two variants interleaved so that a
busy machine slows both alike. Also prints the largest difference between the two activations
and their gradients on a wide range of inputs. A benchmark, not a test: it asserts nothing.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from chdlite import configs, latency, nets  # noqa: E402
from chdlite.planners import diffuser  # noqa: E402


def interleaved_medians(fns: dict, repeats: int, warmup: int) -> dict:
    """name -> median seconds of fn(), the calls interleaved (``chdlite.latency.time_calls``)."""
    latency.time_calls(fns, warmup)
    return {name: statistics.median(v) for name, v in latency.time_calls(fns, repeats).items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    a = ap.parse_args(argv)
    for name in ("threads", "repeats", "warmup"):
        if getattr(a, name) < (0 if name == "warmup" else 1):
            ap.error(f"--{name} must be >= {0 if name == 'warmup' else 1}")
    torch.set_num_threads(a.threads)
    cfg = configs.get("diffuser-umaze")
    B, H = cfg.batch_size, cfg.horizon
    print(f"# torch {torch.__version__}, {a.threads} thread(s), CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()}, median of {a.repeats}")

    x = torch.linspace(-60.0, 60.0, 200_001, dtype=torch.float32, requires_grad=True)
    y_ref = torch.nn.functional.mish(x)
    (g_ref,) = torch.autograd.grad(y_ref.sum(), x)
    y = nets.Mish()(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    print(f"# on [-60, 60]: largest |difference| {float((y - y_ref).detach().abs().max()):.1e} (values), "
          f"{float((g - g_ref).abs().max()):.1e} (gradients)")

    print(f"\n{'activation on [B, C, L]':28s} {'torch fwd ms':>13s} {'chdlite fwd ms':>15s} "
          f"{'torch f+b ms':>13s} {'chdlite f+b ms':>15s}")
    acts = {"torch": torch.nn.Mish(), "chdlite": nets.Mish()}
    # the three levels of a training batch, then one level of a plan's batch of one (below
    # nets.Mish's `small` threshold, where it hands over to torch's kernel)
    shapes = [(B, cfg.dim * mult, H // 2 ** k) for k, mult in enumerate(cfg.dim_mults)] + [(1, cfg.dim, H)]
    for shape in shapes:
        xs = torch.randn(shape, requires_grad=True)
        grad = torch.randn(shape)
        fwd = interleaved_medians({n: (lambda f=f: f(xs.detach())) for n, f in acts.items()}, a.repeats, a.warmup)
        both = interleaved_medians({n: (lambda f=f: f(xs).backward(grad)) for n, f in acts.items()},
                                   a.repeats, a.warmup)
        print(f"{str(list(shape)):28s} {1e3 * fwd['torch']:13.2f} {1e3 * fwd['chdlite']:15.2f} "
              f"{1e3 * both['torch']:13.2f} {1e3 * both['chdlite']:15.2f}")

    torch.manual_seed(0)
    net_new, _ = diffuser.build(cfg)
    net_old = nets.with_torch_mish(diffuser.build(cfg)[0])
    net_old.load_state_dict(net_new.state_dict())
    x0 = torch.randn(B, H, 6)
    t = torch.randint(1, cfg.n_diffusion_steps + 1, (B,))
    cond = torch.randn(B, net_new.embed.cond_dim) if net_new.embed.cond_dim else None
    steps = {}
    for name, net in (("torch", net_old), ("chdlite", net_new)):
        opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)

        def step(net=net, opt=opt):
            loss = ((net(x0, t, cond) - x0) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        steps[name] = step
    med = interleaved_medians(steps, max(5, a.repeats // 3), a.warmup)
    print(f"\n# one training step of {cfg.name} (batch {B}, horizon {H}, width {cfg.dim} x {tuple(cfg.dim_mults)})")
    for name, sec in med.items():
        print(f"{name + ' Mish':14s} {1e3 * sec:8.1f} ms")
    print(f"ratio chdlite / torch: {med['chdlite'] / med['torch']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
