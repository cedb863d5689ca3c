"""chdlite: the library behind the CHD reproduction book.

    import chdlite
    cfg = chdlite.configs.get("diffuser-umaze", budget="default")
    planner = chdlite.train(cfg)                 # trains, or loads the cached result
    plan = planner.plan(obs, goal_xy, seed=0)    # Plan(states [H, 4], actions [H, 2], subgoals)
    scores = chdlite.evaluate(planner, "chdlite/PymunkMaze-UMaze-v0", episodes=50, seed=0)

Importing the package registers the Gymnasium ids ``chdlite/PymunkMaze-{UMaze,Medium,Large}-v0``
and ``chdlite/Kitchen-{Easy,Medium,Hard}-v0`` (the toy kitchen, ``chdlite.envs.kitchen``).
"""
from chdlite import configs, envs  # noqa: F401  (envs registers the Gymnasium ids)
from chdlite import hier_configs  # noqa: F401  (registers the mazes' BHD and CHD configs)
from chdlite import kitchen_configs  # noqa: F401  (registers the kitchen's diffusion configs)
from chdlite.evaluation import evaluate  # noqa: F401
from chdlite.planners.base import Plan, Planner  # noqa: F401

__version__ = "0.1.0"

_TRAINERS = {}
_JOBS = {}           # kind -> training_jobs(cfg, retrain): the models a config still needs
_PARTED_KINDS = ("bhd", "chd")   # kinds whose training_jobs also take parts=[...] (chdlite.planners.hierarchy)


def _trainer(kind: str):
    if not _TRAINERS:
        from chdlite.planners import bhd, chd, diffuser, hierarchy, jdm
        _TRAINERS.update(diffuser=diffuser.train, jdm=jdm.train, bhd=bhd.train, chd=chd.train)
        _JOBS.update(diffuser=diffuser.training_jobs, jdm=jdm.training_jobs, bhd=hierarchy.training_jobs,
                     chd=hierarchy.training_jobs)
    if kind not in _TRAINERS:
        raise ValueError(f"no planner of kind {kind!r}; known kinds: {sorted(_TRAINERS)}")
    return _TRAINERS[kind]


def register_trainer(kind: str, train_fn):
    """Let a planner module add its ``train(cfg, retrain=False, progress=True)`` to :func:`train`."""
    _trainer("diffuser")  # fill the built-ins first
    _TRAINERS[kind] = train_fn


def train(cfg, retrain: bool = False, progress: bool = True):
    """Train the planner a config describes, or load the cached model of the same config."""
    return _trainer(cfg.kind)(cfg, retrain=retrain, progress=progress)


def train_many(cfgs, retrain: bool = False, progress: bool = True, ahead=()) -> list:
    """:func:`train` of each config, in order. With ``$CHDLITE_TRAIN_PROCESSES`` above 1 the
    models they miss from the cache (a model two configs share counts once) first train side by
    side in child processes (:mod:`chdlite.workers`); a kind without jobs trains here, in turn.

    ``ahead``: models a later chapter will load, trained in the same child processes so that a
    core the ``cfgs`` leave idle does some of that chapter's work; they are not loaded or
    returned. Each item is a config (all its models) or ``(cfg, parts)`` for a BHD / CHD config
    (``parts`` from ``"hl"``, ``"ll"``, ``"classifier"``). They train only when child processes
    run; otherwise they are left to the chapter that needs them."""
    from chdlite import workers
    cfgs = list(cfgs)
    jobs = {}
    for c in cfgs:
        _trainer(c.kind)
        for j in _JOBS.get(c.kind, lambda cfg, retrain: [])(c, retrain):
            jobs.setdefault(j.path, j)
    for item in ahead:
        c, parts = item if isinstance(item, tuple) else (item, None)
        _trainer(c.kind)
        if parts is not None and c.kind not in _PARTED_KINDS:
            raise ValueError(f"ahead: {c.name} (kind {c.kind!r}) is one model; give the config alone, without parts")
        found = _JOBS.get(c.kind, lambda cfg, retrain: [])(c, False, **({} if parts is None else {"parts": parts}))
        for j in found:
            jobs.setdefault(j.path, j)
    if workers.run_jobs(list(jobs.values()), progress):
        retrain = False                          # just trained: load them
    return [train(c, retrain=retrain, progress=progress) for c in cfgs]
