"""chdlite.workers: a config's missing models trained side by side in child processes."""
from functools import partial

import pytest
import torch

import chdlite
from chdlite import configs, workers
from conftest import TINY_HIER

TINY_FLAT = dict(train_steps=6, n_diffusion_steps=4, horizon=16, dim=8, dim_mults=(1, 2), batch_size=4,
                 snapshot_every=0, data=dict(n_steps=3000))


def tiny_configs():
    return [configs.get("chd-umaze", **TINY_HIER), configs.get("bhd-umaze", **TINY_HIER),
            configs.get("diffuser-umaze", **TINY_FLAT)]


def ema_weights(planners) -> dict:
    chd, bhd, flat = planners
    out = {f"{p.cfg.kind} {k}": v["ema"] for p in (chd, bhd) for k, v in p.payloads.items() if v is not None}
    out["diffuser"] = flat.checkpoint["ema"]
    return out


def same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return torch.equal(a, b)


def test_child_processes_train_what_the_calling_process_would(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CHDLITE_TRAIN_THREADS", "1")
    monkeypatch.setenv(workers.TRAIN_PROCESSES_ENV, "1")
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path / "here"))
    here = ema_weights(chdlite.train_many(tiny_configs(), progress=False))
    assert not (tmp_path / "here" / "logs").exists()          # one process: nothing was spawned

    monkeypatch.setenv(workers.TRAIN_PROCESSES_ENV, "2")
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path / "children"))
    # chdlite.train of one hierarchy: its three models in children, then loaded here
    capsys.readouterr()
    bhd = chdlite.train(tiny_configs()[1], progress=True)
    said = capsys.readouterr().out
    assert "training 3 models in 2 processes" in said, said
    assert all(p["from_cache"] for p in bhd.payloads.values())
    # train_many: BHD and CHD share the HL and the LL, which are cached now, so two models remain
    children = ema_weights(chdlite.train_many(tiny_configs(), progress=True))
    said = capsys.readouterr().out
    assert "training 2 models in 2 processes" in said, said
    done = [line.split()[0] for line in said.splitlines() if line.endswith(" s") and "trained in" in line]
    assert sorted(done) == ["chd-umaze", "diffuser-umaze"], said
    assert len(list((tmp_path / "children" / "logs").glob("*.log"))) == 5
    assert same(here, children)

    # all cached now: another call starts nothing
    chdlite.train_many(tiny_configs(), progress=True)
    assert "training " not in capsys.readouterr().out


def test_models_trained_ahead_fill_the_pool_and_are_only_cached(tmp_path, monkeypatch, capsys):
    from chdlite.training import checkpoint_path
    chd, bhd, flat = tiny_configs()
    monkeypatch.setenv(workers.TRAIN_PROCESSES_ENV, "1")
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path / "one"))
    assert len(chdlite.train_many([flat], progress=False, ahead=[(bhd, ("hl",))])) == 1
    assert not checkpoint_path("hier-hl", bhd.key("hl")).exists()  # no child processes: nothing ahead

    monkeypatch.setenv(workers.TRAIN_PROCESSES_ENV, "2")
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path / "two"))
    capsys.readouterr()
    (planner,) = chdlite.train_many([flat], progress=True, ahead=[(bhd, ("hl", "classifier"))])
    said = capsys.readouterr().out
    assert "training 3 models in 2 processes" in said, said
    assert planner.cfg.name == "diffuser-umaze"
    assert checkpoint_path("hier-hl", bhd.key("hl")).exists()
    assert checkpoint_path("hier-classifier", bhd.classifier_key()).exists()
    assert not checkpoint_path("bhd-ll", bhd.key("ll")).exists()
    # the later chapter trains only what was not ahead: BHD's LL (alone, so in this process)
    loaded = chdlite.train(bhd, progress=True)
    assert "training " not in capsys.readouterr().out
    assert loaded.payloads["hl"]["from_cache"] and not loaded.payloads["ll"]["from_cache"]
    # whole configs ahead: the Diffuser is cached and CHD's LL is BHD's, so one model is missing,
    # and one job alone is left to the chapter that loads it
    chdlite.train_many([], ahead=[chd, flat], progress=True)
    assert "training " not in capsys.readouterr().out
    assert not checkpoint_path("hier-classifier", chd.classifier_key()).exists()


def test_parts_ahead_are_checked():
    chd, bhd, flat = tiny_configs()
    with pytest.raises(ValueError, match=r"has no part\(s\) \['decoder'\]; its parts are \['ll', 'hl', 'classifier'\]"):
        chdlite.train_many([], ahead=[(bhd, ("hl", "decoder"))])
    with pytest.raises(ValueError, match="is one model; give the config alone"):
        chdlite.train_many([], ahead=[(flat, ("hl",))])
    none = configs.get("chd-umaze", classifier="none", **TINY_HIER)
    with pytest.raises(ValueError, match=r"classifier='none'"):
        chdlite.train_many([], ahead=[(none, ("classifier",))])


def test_a_failed_child_names_its_job_and_shows_its_log(tmp_path, monkeypatch):
    monkeypatch.setenv(workers.TRAIN_PROCESSES_ENV, "2")
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path))
    jobs = [workers.Job("broken", tmp_path / "a.pt", partial(configs.get, "no-such-config")),
            workers.Job("silent", tmp_path / "b.pt", partial(int, "3"))]
    with pytest.raises(workers.TrainingJobError) as err:
        workers.run_jobs(jobs, progress=False)
    msg = str(err.value)
    assert ("'broken' failed (exit code 1)" in msg and "no-such-config" in msg) or \
           ("'silent' failed (no checkpoint at" in msg)


def test_bad_settings_are_refused(tmp_path, monkeypatch):
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv(workers.TRAIN_PROCESSES_ENV, bad)
        with pytest.raises(ValueError, match="CHDLITE_TRAIN_PROCESSES must be a positive integer"):
            workers.train_processes()
    monkeypatch.delenv(workers.TRAIN_PROCESSES_ENV)
    assert workers.train_processes() == 1
    job = workers.Job("a", tmp_path / "x.pt", partial(int, "1"))
    with pytest.raises(ValueError, match="two jobs write the same checkpoint"):
        workers.run_jobs([job, workers.Job("b", tmp_path / "x.pt", partial(int, "2"))])


# -- forked_map: evaluation episodes in forked children --------------------------------------------
def test_forked_map_runs_in_children_in_order_and_reads_what_it_inherits():
    import os
    table = {"scale": 3, "fn": lambda i: i * i}           # a lambda: unpicklable, and it need not be
    fn = lambda i: (table["scale"] * table["fn"](i), os.getpid())
    out = workers.forked_map(fn, 7, processes=2)
    assert [v for v, _ in out] == [3 * i * i for i in range(7)]
    pids = {p for _, p in out}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2     # it forked: nothing ran here
    assert workers.forked_map(fn, 3, processes=1) == [(3 * i * i, os.getpid()) for i in range(3)]
    assert workers.forked_map(fn, 0, processes=2) == []


def test_forked_map_raises_a_childs_error_and_rejects_bad_counts():
    def fn(i):
        if i == 2:
            raise ValueError("episode 2 went wrong")
        return i
    with pytest.raises(ValueError, match="episode 2 went wrong"):
        workers.forked_map(fn, 4, processes=2)
    with pytest.raises(ValueError, match="n must be >= 0"):
        workers.forked_map(fn, -1, processes=2)
    with pytest.raises(ValueError, match="processes must be >= 1"):
        workers.forked_map(fn, 3, processes=0)


def test_evaluate_in_forked_processes_matches_one_after_the_other(isolated_cache, monkeypatch):
    import numpy as np
    from chdlite.evaluation import evaluate
    chd, _, flat = chdlite.train_many(tiny_configs(), progress=False)
    assert chd.cfg.parallel == "threads"      # the async sampler's worker thread must exist in a child
    for planner in (chd, flat):
        runs = {}
        for n in ("1", "2"):
            monkeypatch.setenv(workers.EVAL_PROCESSES_ENV, n)
            runs[n] = evaluate(planner, planner.cfg.env_id, episodes=5, seed=3, reference=False, progress=False)
        a, b = runs["1"], runs["2"]
        assert np.array_equal(a.returns, b.returns) and np.array_equal(a.start_cells, b.start_cells)
        for x, y in zip(a.episodes, b.episodes):
            assert x.seed == y.seed and np.array_equal(x.plan.states, y.plan.states) and np.array_equal(x.path, y.path)
