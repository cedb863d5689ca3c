"""Test-wide settings: one intra-op thread, so tests stay fast when the cores are shared
(two oversubscribed OpenMP threads can run an order of magnitude slower than one)."""
import torch

torch.set_num_threads(1)
