"""The book's structure: Quickstart and CI agree, chapters are clean Jupytext pairs, pins are exact.

These tests read files only (no notebook is executed), so they take about a second.
"""
from __future__ import annotations

import ast
import json
import os
import re
import sys
import tomllib
from pathlib import Path

import jupytext
import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK_FOLDERS = ("book", "exercises")
SKIP_PARTS = {".ipynb_checkpoints", "_build"}
SKELETON = ("What you'll learn", "Summary", "Exercises")
TORCH_PIN = "torch==2.13.0"


# ---------------------------------------------------------------- helpers

def _files(folder: str, suffix: str) -> list[Path]:
    root = REPO / folder
    if not root.is_dir():
        return []
    return sorted(
        p for p in root.rglob("*" + suffix)
        if not SKIP_PARTS.intersection(p.relative_to(root).parts)
        and p.name.lower() != "readme.md"
    )


def _rel(p: Path) -> str:
    return p.relative_to(REPO).as_posix()


def _stems(suffix: str) -> set[str]:
    return {_rel(p)[: -len(suffix)] for f in NOTEBOOK_FOLDERS for p in _files(f, suffix)}


def _pairs() -> list[str]:
    return sorted(_stems(".md") & _stems(".ipynb"))


def _chapters() -> list[Path]:
    return _files("book", ".md")


def _all_notebooks() -> list[Path]:
    skip = {".venv", ".cache", ".git", "node_modules"} | SKIP_PARTS
    return sorted(
        p for p in REPO.rglob("*.ipynb")
        if not skip.intersection(p.relative_to(REPO).parts)
        and not any(part.startswith(".") for part in p.relative_to(REPO).parts[:-1])
    )


def _section(markdown: str, heading: str) -> str:
    """Text of the `## heading` section, up to the next heading of level 1 or 2."""
    m = re.search(rf"^##[ \t]+{re.escape(heading)}[ \t]*$(.*?)(?=^#{{1,2}}[ \t]|\Z)",
                  markdown, flags=re.M | re.S)
    assert m, f"README.md has no '## {heading}' section"
    return m.group(1)


def _fenced_blocks(markdown: str) -> list[str]:
    fences = re.findall(r"^(`{3,}|~{3,})[^\n]*\n(.*?)^\1[ \t]*$", markdown, flags=re.M | re.S)
    return [body for _, body in fences]


def _commands(block: str) -> list[str]:
    return [ln.strip() for ln in block.splitlines() if ln.strip() and not ln.strip().startswith("#")]


def quickstart_commands() -> list[str]:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    blocks = _fenced_blocks(_section(text, "Quickstart"))
    assert len(blocks) == 1, f"Quickstart must hold exactly one fenced block, found {len(blocks)}"
    return _commands(blocks[0])


def _cell_view(cells) -> list[tuple[str, str, tuple]]:
    """What must agree between the two files of a pair: type, source and nbmake's tags."""
    out = []
    for c in cells:
        source = c["source"] if isinstance(c["source"], str) else "".join(c["source"])
        tags = tuple(c.get("metadata", {}).get("tags", ()))
        out.append((c["cell_type"], source, tags))
    return out


# ---------------------------------------------------------------- (a) Quickstart and CI

def test_quickstart_has_exactly_two_commands():
    cmds = quickstart_commands()
    assert len(cmds) == 2, f"Quickstart must hold exactly two commands, found {cmds}"
    assert len(set(cmds)) == 2, f"the two Quickstart commands are the same: {cmds}"
    assert any(c.split()[-1] == "lab" for c in cmds), f"no `lab` command in {cmds}"
    assert any(c.split()[-1] == "test" for c in cmds), f"no `test` command in {cmds}"


def test_ci_runs_the_quickstart_test_command_verbatim():
    ci = REPO / ".ci" / "run"
    assert ci.is_file(), ".ci/run is missing"
    assert os.access(ci, os.X_OK), ".ci/run is not executable"
    text = ci.read_text(encoding="utf-8")
    assert "set -euo pipefail" in text, ".ci/run must `set -euo pipefail`"
    test_cmd = next(c for c in quickstart_commands() if c.split()[-1] == "test")
    lines = [ln.strip() for ln in text.splitlines()]
    assert test_cmd in lines, f".ci/run does not run the README's test command {test_cmd!r} verbatim"


def test_run_py_uses_only_the_standard_library():
    tree = ast.parse((REPO / "run.py").read_text(encoding="utf-8"))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    assert not names - set(sys.stdlib_module_names), f"run.py imports {names - set(sys.stdlib_module_names)}"


# ---------------------------------------------------------------- (b) pairing

def test_there_are_chapters():
    assert _chapters(), "book/ holds no chapter .md"


@pytest.mark.parametrize("stem", sorted(_stems(".md") - _stems(".ipynb")) or [None])
def test_every_md_has_its_ipynb(stem):
    assert stem is None, f"{stem}.md has no paired {stem}.ipynb: run `jupytext --sync {stem}.md`"


@pytest.mark.parametrize("stem", sorted(_stems(".ipynb") - _stems(".md")) or [None])
def test_every_ipynb_has_its_md(stem):
    assert stem is None, f"{stem}.ipynb has no paired {stem}.md (the .md is the source)"


# ---------------------------------------------------------------- (c) same cells

@pytest.mark.parametrize("stem", _pairs())
def test_pair_has_the_same_cells(stem):
    md = jupytext.read(REPO / f"{stem}.md")
    nb = json.loads((REPO / f"{stem}.ipynb").read_text(encoding="utf-8"))
    a, b = _cell_view(md.cells), _cell_view(nb["cells"])
    hint = f"{stem}.md and {stem}.ipynb differ: edit the .md, then `jupytext --sync {stem}.md`"
    assert len(a) == len(b), f"{hint} ({len(a)} cells vs {len(b)})"
    for i, (ca, cb) in enumerate(zip(a, b)):
        assert ca == cb, f"{hint} (first difference at cell {i}: {ca[0]} vs {cb[0]})"


# ---------------------------------------------------------------- (d) no outputs

@pytest.mark.parametrize("path", [_rel(p) for p in _all_notebooks()])
def test_notebook_has_no_outputs(path):
    nb = json.loads((REPO / path).read_text(encoding="utf-8"))
    for i, cell in enumerate(nb["cells"]):
        if cell["cell_type"] != "code":
            continue
        assert not cell.get("outputs"), f"{path} cell {i} has outputs: clear them before committing"
        assert cell.get("execution_count") is None, f"{path} cell {i} has an execution count"


# ---------------------------------------------------------------- (e) skeleton

@pytest.mark.parametrize("path", [_rel(p) for p in _chapters()])
def test_chapter_has_the_skeleton_headings(path):
    nb = jupytext.read(REPO / path)
    headings = []
    for cell in nb.cells:
        if cell.cell_type == "markdown":
            headings += [m.strip().replace("\u2019", "'")
                         for m in re.findall(r"^##[ \t]+(.+?)[ \t]*$", cell.source, flags=re.M)]
    missing = [h for h in SKELETON if h not in headings]
    assert not missing, f"{path} lacks the heading(s) {['## ' + h for h in missing]}"
    order = [headings.index(h) for h in SKELETON]
    assert order == sorted(order), f"{path}: the headings {SKELETON} must appear in this order"


# ---------------------------------------------------------------- (f) pins

PIN_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*(\[[A-Za-z0-9._,-]+\])?==[A-Za-z0-9.+!_-]+$")


def _pins() -> list[str]:
    lines = (REPO / "environment.txt").read_text(encoding="utf-8").splitlines()
    return [ln.split("#", 1)[0].strip() for ln in lines if ln.split("#", 1)[0].strip()]


def _name(requirement: str) -> str:
    return re.split(r"[\[=<>!~; ]", requirement, maxsplit=1)[0].lower().replace("_", "-").replace(".", "-")


def test_environment_pins_every_package_exactly():
    pins = _pins()
    assert pins, "environment.txt is empty"
    loose = [p for p in pins if not PIN_RE.match(p)]
    assert not loose, f"environment.txt must pin every package with ==, not: {loose}"
    names = [_name(p) for p in pins]
    assert len(names) == len(set(names)), "environment.txt names a package twice"
    assert TORCH_PIN in pins, f"environment.txt must pin {TORCH_PIN} (a looser torch pulls a CUDA build)"


def test_pyproject_agrees_with_environment():
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    deps = project["project"]["dependencies"]
    assert TORCH_PIN in [d.replace(" ", "") for d in deps], f"pyproject.toml must require {TORCH_PIN}"
    pinned = {_name(p) for p in _pins()}
    # run.py installs chdlite with --no-deps, so environment.txt must cover its dependencies.
    extras = [d for group in project["project"].get("optional-dependencies", {}).values() for d in group]
    missing = sorted({_name(d) for d in deps + extras} - pinned)
    assert not missing, f"pyproject.toml needs {missing}, which environment.txt does not pin"
    jt = project["tool"]["jupytext"]
    assert jt["formats"] == "ipynb,md:myst"
    assert "-jupytext.text_representation.jupytext_version" in jt["notebook_metadata_filter"]


# ---------------------------------------------------------------- (e) the README's equation table

def _equation_table_references():
    """(path, name) for every name the README's equation table places in a library file."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    rows = [ln for ln in _section(text, "Where each equation of the paper lives").splitlines()
            if ln.startswith("|") and "`" in ln]
    out = []
    for row in rows:
        code = row.split("|")[3]
        code = re.sub(r"\([^()]*\)", "", code)            # asides in parentheses name options, not code
        for part in code.split(";"):
            ticks = re.findall(r"`([^`]+)`", part)
            if not ticks or not ticks[0].endswith(".py"):
                continue
            out += [(ticks[0], name) for name in ticks[1:]]
    return out


def test_readme_equation_table_points_at_code_that_exists():
    import importlib
    import inspect

    refs = _equation_table_references()
    assert len(refs) > 30, f"the equation table names too little code ({len(refs)} references)"
    missing = []
    for path, name in refs:
        assert (REPO / path).is_file(), f"the README's equation table names {path}, which does not exist"
        if not path.startswith("chdlite/"):
            continue
        module = importlib.import_module(path[:-3].replace("/", "."))
        obj = module
        try:
            for attr in name.split("."):
                obj = getattr(obj, attr)
        except AttributeError:
            # a method named without its class: any class defined in the module may hold it
            classes = [c for _, c in inspect.getmembers(module, inspect.isclass) if c.__module__ == module.__name__]
            if not any(hasattr(c, name) for c in classes):
                missing.append(f"{path}: {name}")
    assert not missing, f"the README's equation table names code that does not exist: {missing}"


def load_run_py():
    """run.py as a module (it is a script, not part of the package)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("run_py", REPO / "run.py")
    run_py = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_py)
    return run_py


def test_lab_serves_the_repository_root_so_book_and_exercises_are_both_reachable():
    run_py = load_run_py()
    cmd, cwd = run_py.lab_command("/venv", ["--no-browser"])
    assert Path(cwd).resolve() == REPO.resolve()
    assert (Path(cwd) / "book").is_dir() and (Path(cwd) / "exercises").is_dir()
    assert "--LabApp.default_url=/lab/tree/book" in cmd and "--no-browser" in cmd
    mine, _ = run_py.lab_command("/venv", ["--LabApp.default_url=/lab/tree/exercises"])
    assert "--LabApp.default_url=/lab/tree/book" not in mine


def test_run_py_test_workers_default_to_two_and_refuse_a_bad_count(monkeypatch):
    run_py = load_run_py()
    monkeypatch.delenv(run_py.WORKERS_ENV, raising=False)
    monkeypatch.setattr(run_py.os, "cpu_count", lambda: 8)
    assert run_py.test_workers() == 2
    monkeypatch.setattr(run_py.os, "cpu_count", lambda: 1)
    assert run_py.test_workers() == 1 and run_py.worker_args(1) == []
    monkeypatch.setenv(run_py.WORKERS_ENV, "3")
    assert run_py.test_workers() == 3 and run_py.worker_args(3) == ["-n", "3", "--dist", "load"]
    for bad in ("0", "-1", "two", "2.5", ""):
        monkeypatch.setenv(run_py.WORKERS_ENV, bad)
        with pytest.raises(run_py.SetupError, match="CHDLITE_TEST_WORKERS"):
            run_py.test_workers()


def test_run_py_test_gives_a_lone_training_one_thread_only_beside_another_worker(monkeypatch):
    from chdlite.training import TRAIN_THREADS_ENV
    run_py = load_run_py()
    assert run_py.TRAIN_THREADS_ENV == TRAIN_THREADS_ENV      # run.py cannot import chdlite
    assert run_py.env_for_test_command(2) == {"OMP_WAIT_POLICY": "PASSIVE", TRAIN_THREADS_ENV: "1"}
    assert run_py.env_for_test_command(1) == {"OMP_WAIT_POLICY": "PASSIVE"}
