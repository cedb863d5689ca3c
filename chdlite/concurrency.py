"""Running the HL and LL calls of one CHD round side by side (Algorithm 2's parallel sampler).

:class:`Concurrent` runs two callables at once (a worker thread, or two CUDA streams) or one after
the other; :func:`trace_network` turns a denoiser into a graph that runs without the GIL, so that
two threads can really overlap on a CPU.
"""
from __future__ import annotations

import os
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Callable, Optional

import torch
from torch import nn

from chdlite.training import torch_threads


class Concurrent:
    """Runs the two independent network evaluations of one round at the same time.

    * ``mode="threads"``: the first callable (the HL call) goes to a persistent worker thread
      while the second (the LL call) runs in the calling thread, so two threads work at once.
      torch releases the GIL inside its ops and a traced network (:func:`trace_network`) runs its
      whole graph without it, so the two calls overlap. While a plan runs
      (:meth:`session`), torch's intra-op thread count is set to ``intra_op_threads`` (default:
      cores // 2, capped by the current setting) so that the two calls do not oversubscribe the
      cores, and restored afterwards. One intra-op thread per call suits small networks: OpenMP
      teams of two that share cores wait for each other.
    * On CUDA each of the two threads launches on its own stream (launch overhead overlaps on
      the host, kernels on the device). This path has not run on a GPU yet.
    * ``mode="serial"``: one call after the other in the calling thread (the reference).

    Grad mode is thread-local in torch, so the worker runs its callable under ``torch.no_grad()``.
    A session holds a lock: two plans that share one ``Concurrent`` run one after the other.
    Chapter 6 and ``benchmarks/plan_latency.py`` measure what the overlap saves.
    """

    def __init__(self, mode: str = "threads", device="cpu", intra_op_threads: Optional[int] = None):
        if mode not in ("threads", "serial"):
            raise ValueError(f"parallel mode must be 'threads' or 'serial', got {mode!r}")
        self.mode = mode
        self.device = torch.device(device)
        self.intra_op_threads = intra_op_threads
        self._pool: Optional[ThreadPoolExecutor] = None
        self._pid: Optional[int] = None       # the process that started _pool
        self._streams = None
        self._lock = threading.Lock()

    def _ensure(self):
        if self._pool is not None and self._pid != os.getpid():
            # a forked child (chdlite.workers.forked_map) inherits the pool object but not its
            # thread: work submitted to it would never run. Start this process's own.
            self._pool = None
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="chd-round")
            self._pid = os.getpid()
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
        if self._pool is not None and self._pid == os.getpid():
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
    op, which is what lets the HL and LL calls of an async round overlap on a CPU (an eager
    module holds the GIL between its many small ops, and two threads then mostly take turns).

    torch 2.13 marks ``jit.trace`` deprecated (the warning is silenced here); ``torch.compile``
    or ``torch.export`` would replace it but neither releases the GIL for a whole call on the
    CPU. If tracing fails the eager module is returned, with a warning.
    """
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            return torch.jit.trace(net, example, check_trace=False)
        except Exception as e:  # an exotic module or a torch without jit: plan eagerly
            warnings.warn(f"torch.jit.trace failed ({type(e).__name__}: {e}); using the eager network")
            return net
