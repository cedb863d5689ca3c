"""The paper's reported numbers, in one place, for the chapters to show beside ours.

Transcribed from the paper (CoRL 2025). Each value is (mean, +-) as printed; App. E.1 says the
maze results are the "mean and standard deviation" over 150 seeds, so +- is a standard
deviation. Nothing here is used in any computation.
"""
from __future__ import annotations

#: Fig. 3 (right), D4RL-normalised reward, 150 seeds: MAZE2D[task][maze][method] = (mean, pm).
MAZE_RESULTS = {
    "maze2d": {
        "umaze": {"diffuser": (113.9, 3.1), "dd": (116.2, 2.7), "bhd": (118.5, 5.4), "hmdi": (120.1, 2.5),
                  "shd": (128.4, 3.6), "chd": (142.8, 2.9)},
        "medium": {"diffuser": (121.5, 2.7), "dd": (122.3, 2.1), "bhd": (127.1, 5.3), "hmdi": (121.8, 1.6),
                   "shd": (135.6, 3.0), "chd": (149.3, 3.3)},
        "large": {"diffuser": (123.0, 6.4), "dd": (125.9, 1.6), "bhd": (129.0, 8.5), "hmdi": (128.6, 2.9),
                  "shd": (155.8, 2.5), "chd": (179.1, 4.7)},
    },
    "multi2d": {
        "umaze": {"diffuser": (128.9, 1.8), "dd": (128.2, 2.1), "bhd": (145.0, 2.8), "hmdi": (131.3, 1.8),
                  "shd": (144.1, 1.2), "chd": (149.5, 2.3)},
        "medium": {"diffuser": (127.2, 3.4), "dd": (127.2, 3.4), "bhd": (130.3, 4.7), "hmdi": (131.6, 1.9),
                   "shd": (140.2, 1.6), "chd": (159.9, 4.1)},
        "large": {"diffuser": (132.1, 5.8), "dd": (130.5, 4.2), "bhd": (150.8, 6.0), "hmdi": (135.4, 2.2),
                  "shd": (165.5, 0.6), "chd": (187.4, 4.8)},
    },
}

#: Table 2 (ablations), averages over U-maze, Medium and Large (maze rows, 150 trials each).
#: Keys: "none" = w/o classifier, "hl" = HL classifier only, "trajectory" = w/o segment-wise.
ABLATIONS = {
    "maze2d": {"none": (122.5, 6.3), "hl": (138.1, 3.4), "trajectory": (142.1, 4.5), "chd": (157.1, 3.6)},
    "multi2d": {"none": (142.4, 4.8), "hl": (146.9, 5.0), "trajectory": (152.2, 5.3), "chd": (165.6, 3.7)},
}

#: Table 1 (robot task planning, Kitchen World), completed sub-tasks of 10, mean +- as printed,
#: 1000 trials: KITCHEN_RESULTS[task][difficulty][method]. The VLM row is ChatGPT-4o, which
#: cannot run offline; it is shown, labelled as the paper's, never re-run.
KITCHEN_RESULTS = {
    "single": {
        "easy": {"vlm": (4.71, 0.8), "transformer": (5.03, 0.8), "diffuser": (6.34, 1.4), "bhd": (6.94, 1.3),
                 "chd": (8.01, 1.6)},
        "medium": {"vlm": (3.87, 0.9), "transformer": (4.37, 0.7), "diffuser": (3.51, 1.6), "bhd": (5.35, 1.9),
                   "chd": (5.73, 1.4)},
        "hard": {"vlm": (3.54, 1.1), "transformer": (4.03, 0.9), "diffuser": (2.43, 1.9), "bhd": (4.17, 1.7),
                 "chd": (5.10, 1.6)},
    },
    "multi": {
        "easy": {"vlm": (4.45, 0.8), "transformer": (4.92, 0.8), "diffuser": (5.85, 1.3), "bhd": (6.81, 1.5),
                 "chd": (7.34, 1.4)},
        "medium": {"vlm": (3.89, 0.8), "transformer": (4.45, 0.7), "diffuser": (3.14, 1.5), "bhd": (4.93, 1.2),
                   "chd": (5.65, 1.7)},
        "hard": {"vlm": (3.41, 1.0), "transformer": (4.02, 1.0), "diffuser": (2.08, 1.8), "bhd": (3.84, 1.4),
                 "chd": (4.52, 1.6)},
    },
}

#: Table 2 (ablations), kitchen rows: averages of completed sub-tasks over Easy, Medium, Hard
#: (its footnote says 10,000 trials per setting, where Table 1 says 1000).
KITCHEN_ABLATIONS = {
    "single": {"none": (4.52, 2.2), "hl": (5.53, 1.7), "trajectory": (5.77, 1.4), "chd": (6.28, 1.5)},
    "multi": {"none": (4.16, 2.4), "hl": (5.18, 1.5), "trajectory": (5.42, 1.5), "chd": (5.84, 1.6)},
}

#: Table 3, maze navigation, 8x RTX A5000: training hours to convergence, seconds per plan.
TIMES = {
    "train_hours": {"diffuser": 15.0, "bhd": 5.0, "chd": 5.2},
    "sample_seconds": {"diffuser": 1.51, "bhd": 0.95, "chd": 0.54},
}

#: Table 5, maze hyperparameters: subgoals K, LL horizon h, flat horizon, diffusion steps.
MAZE_HYPERPARAMETERS = {
    "umaze": {"episode": 300, "K": 5, "h": 32, "flat_horizon": 120, "T_flat": 64, "T_hier": 32},
    "medium": {"episode": 600, "K": 12, "h": 32, "flat_horizon": 320, "T_flat": 256, "T_hier": 32},
    "large": {"episode": 800, "K": 16, "h": 32, "flat_horizon": 448, "T_flat": 256, "T_hier": 32},
}


def maze_score(method: str, maze: str, task: str = "maze2d"):
    """(mean, pm) of the paper's Fig. 3 for ``method`` on ``maze``; a clear error for unknown keys."""
    if task not in MAZE_RESULTS:
        raise KeyError(f"unknown task {task!r}; the paper reports {sorted(MAZE_RESULTS)}")
    if maze not in MAZE_RESULTS[task]:
        raise KeyError(f"unknown maze {maze!r}; the paper reports {sorted(MAZE_RESULTS[task])}")
    if method not in MAZE_RESULTS[task][maze]:
        raise KeyError(f"the paper reports no {method!r} on {maze}; it has {sorted(MAZE_RESULTS[task][maze])}")
    return MAZE_RESULTS[task][maze][method]
