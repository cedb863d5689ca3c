"""benchmarks/chapter_times.py: it runs the notebooks it is given on the cache it is given, and
reports each one's cells and the models it added (a failing notebook makes it exit non-zero)."""
import importlib.util
import json
from pathlib import Path

import nbformat
import pytest

from chdlite.training import save_checkpoint
from chdlite.nets import MLPDenoiser

PATH = Path(__file__).parent.parent / "benchmarks" / "chapter_times.py"


def load():
    spec = importlib.util.spec_from_file_location("chapter_times", PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def notebook(path: Path, *sources: str) -> Path:
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(s) for s in sources])
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, path)
    return path


def test_reports_cells_and_the_models_a_notebook_added(tmp_path, monkeypatch):
    monkeypatch.setenv("CHDLITE_CACHE", str(tmp_path / "unused"))
    bench = load()
    cache = tmp_path / "cache"
    net = MLPDenoiser(4, 2, hidden=8, depth=1)
    save_checkpoint(cache / "models" / "toy-old.pt", kind="toy", config={"a": 1}, modules={"net": net},
                    ema={"net": net}, extra={"train_seconds": 1.0, "train_threads": 1})
    # the kernel writes a checkpoint into the cache it was given (the variable it inherits)
    writer = notebook(tmp_path / "a.ipynb", "import os, torch\nfrom chdlite.nets import MLPDenoiser\n"
                      "from chdlite.training import save_checkpoint\nnet = MLPDenoiser(4, 2, hidden=8, depth=1)",
                      "save_checkpoint(os.path.join(os.environ['CHDLITE_CACHE'], 'models', 'toy-new.pt'), kind='toy',"
                      " config={'a': 2}, modules={'net': net}, ema={'net': net},"
                      " extra={'train_seconds': 7.5, 'train_threads': 2})")
    out = tmp_path / "times.json"
    assert bench.main([str(writer), "--cache", str(cache), "--out", str(out), "--top", "1"]) == 0
    rep = json.loads(out.read_text())
    (only,) = rep["notebooks"]
    assert rep["cold"] is False and Path(rep["cache"]) == cache.resolve() and only["error"] is None
    assert [c["index"] for c in only["cells"]] == [0, 1] and all(c["seconds"] >= 0 for c in only["cells"])
    assert only["trained"] == [{"file": "toy-new.pt", "train_seconds": 7.5, "train_threads": 2}]
    assert rep["reference_ms_before"] > 0 and only["reference_ms_after"] > 0


def test_the_reference_workload_scales_with_its_passes_and_restores_the_threads():
    import torch
    bench = load()
    before = torch.get_num_threads()
    one, many = bench.reference_ms(repeats=3, passes=2), bench.reference_ms(repeats=3, passes=16)
    assert torch.get_num_threads() == before
    assert one > 0 and many > 0
    assert 0.25 < many / one < 4            # milliseconds per pass (per repeat would be about 8)


def test_a_failing_notebook_is_reported_and_fails_the_run(tmp_path, capsys):
    bench = load()
    bad = notebook(tmp_path / "bad.ipynb", "x = 1", "raise RuntimeError('boom')", "y = 2")
    assert bench.main([str(bad), "--cache", str(tmp_path / "c")]) == 1
    assert "FAILED" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench.main([str(tmp_path / "missing.ipynb")])
