#!/usr/bin/env python3
"""The book's single entry point (standard library only).

    python3 run.py setup          create/refresh the virtual environment only
    python3 run.py lab [ARGS]     ... then start JupyterLab at the repository root, on book/ (ARGS go to `jupyter lab`)
    python3 run.py test [ARGS]    ... then run every notebook (nbmake) and the unit tests, each
                                  on $CHDLITE_TEST_WORKERS pytest-xdist workers (default min(2, cores);
                                  1 runs them one after the other) (ARGS go to both pytest runs)

The environment lives in .venv/ at the repository root (CHDLITE_VENV=/path moves it). It is
created once and reused; it is recreated only when it is broken. Packages are (re)installed
only when environment.txt or pyproject.toml changed since the last successful install: a
stamp file inside the venv holds a hash of both.

Nothing is registered in the user's home folder: JupyterLab's settings go to
<venv>/share/jupyter/lab/settings/overrides.json, Jupytext's server options to
<venv>/etc/jupyter/jupyter_server_config.json, and the lab workspaces under <venv>/share.

This file avoids syntax newer than Python 3.6 so that an old interpreter reaches the
version check below and prints a clear message instead of a SyntaxError.
"""

import sys

MIN_PYTHON = (3, 11)
if sys.version_info < MIN_PYTHON:
    sys.stderr.write(
        "run.py needs Python %d.%d or newer; this is Python %d.%d (%s).\n"
        "Install Python 3.11+ and run this with it, e.g. `python3.11 run.py test`.\n"
        % (MIN_PYTHON + tuple(sys.version_info[:2]) + (sys.executable,)))
    sys.exit(2)

import hashlib
import json
import os
import shutil
import subprocess
import time
import tomllib

REPO = os.path.dirname(os.path.abspath(__file__))
REQUIREMENTS = os.path.join(REPO, "environment.txt")
PYPROJECT = os.path.join(REPO, "pyproject.toml")
STAMP_NAME = ".chdlite-install-stamp.json"
# Bump when the install recipe below changes, so existing venvs reinstall once.
RECIPE_VERSION = "1"

# JupyterLab opens .md chapters as Jupytext notebooks and does not ask about news.
LAB_OVERRIDES = {
    "@jupyterlab/docmanager-extension:plugin": {
        "defaultViewers": {"markdown": "Jupytext Notebook", "myst": "Jupytext Notebook"}
    },
    "@jupyterlab/apputils-extension:notification": {"fetchNews": "false"},
}

NBMAKE_FOLDERS = ("book", "exercises")
OPTIONAL_NBMAKE_FOLDERS = ("exercises",)  # may be missing or empty for now
NBMAKE_TIMEOUT_S = 900  # per cell
# Notebooks and unit tests run on this many pytest-xdist workers (CHDLITE_TEST_WORKERS overrides;
# 1 runs them one after the other, without xdist). One chapter at a time leaves a core idle for
# much of its run (plans use one torch thread; of two models trained side by side one ends first).
WORKERS_ENV = "CHDLITE_TEST_WORKERS"
# chdlite.training reads it: intra-op torch threads of a model trained in the calling process
TRAIN_THREADS_ENV = "CHDLITE_TRAIN_THREADS"


class SetupError(RuntimeError):
    pass


def say(msg):
    sys.stdout.write("[run.py] " + msg + "\n")
    sys.stdout.flush()


def step(msg):
    sys.stdout.write("\n")
    say("==> " + msg)


def venv_dir():
    path = os.environ.get("CHDLITE_VENV") or os.path.join(REPO, ".venv")
    return os.path.abspath(os.path.expanduser(path))


def venv_bin(venv):
    return os.path.join(venv, "Scripts" if os.name == "nt" else "bin")


def venv_python(venv):
    return os.path.join(venv_bin(venv), "python.exe" if os.name == "nt" else "python")


def venv_env(venv):
    """os.environ with the venv activated, for the child processes."""
    env = dict(os.environ)
    env.pop("PYTHONHOME", None)
    env["VIRTUAL_ENV"] = venv
    env["PATH"] = venv_bin(venv) + os.pathsep + env.get("PATH", "")
    # Keep JupyterLab's workspaces out of the user's home folder.
    env.setdefault("JUPYTERLAB_WORKSPACES_DIR",
                   os.path.join(venv, "share", "jupyter", "lab", "workspaces"))
    return env


def run_cmd(cmd, venv, cwd=REPO):
    say("$ " + " ".join(cmd) + ("" if cwd == REPO else "   (in %s)" % os.path.relpath(cwd, REPO)))
    return subprocess.call(cmd, cwd=cwd, env=venv_env(venv))


def check_call(cmd, venv, what):
    rc = run_cmd(cmd, venv)
    if rc != 0:
        raise SetupError("%s failed (exit code %d): %s" % (what, rc, " ".join(cmd)))


def read_stamp(venv):
    try:
        with open(os.path.join(venv, STAMP_NAME), encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def wanted_hash():
    h = hashlib.sha256()
    h.update(RECIPE_VERSION.encode())
    for path in (REQUIREMENTS, PYPROJECT):
        h.update(b"\0" + os.path.basename(path).encode() + b"\0")
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def venv_problem(venv):
    """Why the venv at `venv` is unusable, or None if it is fine."""
    if not os.path.isfile(os.path.join(venv, "pyvenv.cfg")):
        return "no pyvenv.cfg"
    py = venv_python(venv)
    if not os.path.exists(py):
        return "no interpreter at %s" % py
    try:
        out = subprocess.run(
            [py, "-c", "import sys, pip; print('%d.%d' % sys.version_info[:2])"],
            capture_output=True, text=True, timeout=120, env=venv_env(venv))
    except (OSError, subprocess.SubprocessError) as e:
        return "its interpreter does not run (%s)" % e
    if out.returncode != 0:
        return "its interpreter fails: %s" % (out.stderr.strip().splitlines() or ["?"])[-1]
    major, minor = (int(x) for x in out.stdout.strip().split("."))
    if (major, minor) < MIN_PYTHON:
        return "it runs Python %d.%d (< %d.%d)" % ((major, minor) + MIN_PYTHON)
    stamp = read_stamp(venv)
    if stamp is not None and stamp.get("venv") != venv:
        # Console scripts hold absolute paths: a moved venv is a broken venv.
        return "it was created at %s, not here" % stamp.get("venv")
    return None


def remove_venv(venv):
    looks_like_venv = os.path.isfile(os.path.join(venv, "pyvenv.cfg"))
    if not looks_like_venv and os.listdir(venv):
        raise SetupError(
            "%s exists, is not empty and does not look like a virtual environment "
            "(no pyvenv.cfg); refusing to delete it. Move it away or set CHDLITE_VENV." % venv)
    say("removing %s" % venv)
    shutil.rmtree(venv)


def ensure_venv(venv):
    step("virtual environment: %s" % venv)
    if os.path.exists(venv):
        problem = venv_problem(venv)
        if problem is None:
            say("reusing it")
            return
        say("it is broken (%s): recreating it" % problem)
        remove_venv(venv)
    say("creating it with %s (Python %s)" % (sys.executable, sys.version.split()[0]))
    cmd = [sys.executable, "-m", "venv", venv]
    say("$ " + " ".join(cmd))
    if subprocess.call(cmd) != 0:
        raise SetupError(
            "`%s -m venv` failed. On Debian/Ubuntu install the venv module first "
            "(apt-get install python3-venv)." % sys.executable)
    problem = venv_problem(venv)
    if problem is not None:
        raise SetupError("the new virtual environment at %s is unusable: %s" % (venv, problem))


def ensure_packages(venv):
    step("packages (environment.txt, then chdlite itself in editable mode)")
    want = wanted_hash()
    stamp = read_stamp(venv)
    if stamp is not None and stamp.get("hash") == want:
        say("up to date (environment.txt and pyproject.toml unchanged since %s)"
            % stamp.get("installed_at", "the last install"))
        return
    say("installing: %s" % ("first install" if stamp is None else
                            "environment.txt or pyproject.toml changed"))
    stamp_path = os.path.join(venv, STAMP_NAME)
    if os.path.exists(stamp_path):
        os.remove(stamp_path)  # an interrupted install must not look complete
    py = venv_python(venv)
    t0 = time.time()
    check_call([py, "-m", "pip", "install", "-r", REQUIREMENTS], venv,
               "installing environment.txt")
    check_call([py, "-m", "pip", "install", "-e", REPO, "--no-deps"], venv,
               "installing chdlite (editable)")
    with open(stamp_path, "w", encoding="utf-8") as f:
        json.dump({"hash": want, "venv": venv,
                   "installed_at": time.strftime("%Y-%m-%d %H:%M:%S")}, f, indent=1)
    say("installed in %.0f s" % (time.time() - t0))


def ensure_lab_settings(venv):
    step("JupyterLab settings (inside the venv, nothing in your home folder)")
    path = os.path.join(venv, "share", "jupyter", "lab", "settings", "overrides.json")
    current = read_json_dict(path)
    merged = dict(current)
    merged.update(LAB_OVERRIDES)
    write_json_if_changed(path, merged, ".md chapters open as Jupytext notebooks; no news prompt")


def ensure_jupytext_server_config(venv):
    """Give JupyterLab's Jupytext the metadata filter of pyproject.toml.

    JupyterLab serves book/, so its Jupytext never sees the repository's pyproject.toml.
    Without this, saving a chapter in JupyterLab would add a jupytext_version line to the
    .md header. Pairing (`formats`) is left out on purpose: a notebook run and saved in
    JupyterLab must not write its outputs into the committed .ipynb.
    """
    with open(PYPROJECT, "rb") as f:
        jt = tomllib.load(f).get("tool", {}).get("jupytext", {})
    path = os.path.join(venv, "etc", "jupyter", "jupyter_server_config.json")
    current = read_json_dict(path)
    merged = dict(current)
    section = dict(merged.get("JupytextConfiguration", {}))
    section.update({k: jt[k] for k in ("notebook_metadata_filter",) if k in jt})
    merged["JupytextConfiguration"] = section
    write_json_if_changed(path, merged, "Jupytext in JupyterLab keeps the .md headers stable")


def read_json_dict(path):
    """The JSON object in `path`, or {} when it is missing, unreadable or not an object."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def write_json_if_changed(path, data, why):
    if os.path.isfile(path) and read_json_dict(path) == data:
        say("%s is up to date" % path)
        return
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
    say("wrote %s (%s)" % (path, why))


def setup():
    venv = venv_dir()
    ensure_venv(venv)
    ensure_packages(venv)
    ensure_lab_settings(venv)
    ensure_jupytext_server_config(venv)
    return venv


def has_notebooks(folder):
    for root, dirs, files in os.walk(folder):
        dirs[:] = [d for d in dirs if d != ".ipynb_checkpoints" and "_build" not in d]
        if any(f.endswith(".ipynb") for f in files):
            return True
    return False


def lab_command(venv, args):
    """(command, working folder) of `run.py lab`: JupyterLab served from the repository root, so
    that book/ and exercises/ are both reachable, opening on book/ (a default_url given in ARGS
    wins)."""
    args = list(args)
    if hasattr(os, "geteuid") and os.geteuid() == 0 and "--allow-root" not in args:
        say("running as root (a container?): adding --allow-root")
        args.append("--allow-root")
    if not any(a.startswith("--LabApp.default_url") or a.startswith("--ServerApp.default_url") for a in args):
        args.append("--LabApp.default_url=/lab/tree/book")
    return [venv_python(venv), "-m", "jupyter", "lab"] + args, REPO


def cmd_lab(args):
    venv = setup()
    step("starting JupyterLab at the repository root, on book/ (Ctrl-C twice to stop)")
    cmd, cwd = lab_command(venv, args)
    say("$ " + " ".join(cmd) + "   (in the repository root)")
    say("chapters: book/; exercises: exercises/ (both in the file browser's root); "
        "open a .md file: it opens as a notebook; saving writes the .md only")
    if os.name == "posix":
        os.chdir(cwd)
        os.execve(cmd[0], cmd, venv_env(venv))
    return subprocess.call(cmd, cwd=cwd, env=venv_env(venv))


def test_workers():
    """pytest-xdist workers for `run.py test`: $CHDLITE_TEST_WORKERS, else min(2, cores)."""
    raw = os.environ.get(WORKERS_ENV)
    if raw is None:
        return max(1, min(2, os.cpu_count() or 1))
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1 or str(n) != raw.strip():
        raise SetupError("%s must be a positive integer, got %r" % (WORKERS_ENV, raw))
    return n


def worker_args(n):
    """pytest arguments for n workers: none for one; else xdist's `-n N --dist load`, which hands
    the next notebook to whichever worker is free (two that need one uncached model do not both
    train it: chdlite's cache lets the second wait for the first one's checkpoint)."""
    return [] if n == 1 else ["-n", str(n), "--dist", "load"]


def env_for_test_command(workers):
    """Environment variables that `run.py test` sets where the caller has not: OpenMP threads wait
    without spinning (a spinning thread takes a core from the other worker's process), and with
    more than one worker a model that a kernel trains by itself gets one torch thread (every core
    is busy running notebooks, and a two-thread team beside another busy process waits for its
    second core)."""
    env = {"OMP_WAIT_POLICY": "PASSIVE"}
    if workers > 1:
        env[TRAIN_THREADS_ENV] = "1"
    return env


def cmd_test(args):
    venv = setup()
    py = venv_python(venv)
    failures = []
    workers = test_workers()
    for name, value in env_for_test_command(workers).items():
        os.environ.setdefault(name, value)
    say("%d pytest worker%s (%s)" % (workers, "" if workers == 1 else "s", WORKERS_ENV))

    step("1/2 notebooks: pytest --nbmake %s" % " ".join(f + "/" for f in NBMAKE_FOLDERS))
    # A missing or empty optional folder is left out with a note (given to pytest, it would
    # end the run with exit code 5, "nothing collected"). book/ itself must have notebooks.
    folders = []
    for name in NBMAKE_FOLDERS:
        path = os.path.join(REPO, name)
        if name in OPTIONAL_NBMAKE_FOLDERS and not os.path.isdir(path):
            say("note: %s/ does not exist yet: nothing to run there" % name)
        elif name in OPTIONAL_NBMAKE_FOLDERS and not has_notebooks(path):
            say("note: %s/ has no notebooks yet: nothing to run there" % name)
        else:
            folders.append(name + "/")
    rc = run_cmd([py, "-m", "pytest", "--nbmake", "--nbmake-timeout=%d" % NBMAKE_TIMEOUT_S]
                 + worker_args(workers) + folders + ["--durations=0", "-v"] + list(args), venv)
    if rc == 5:
        say("pytest collected no notebook in %s: that is a failure (book/ must have chapters)"
            % " ".join(folders))
    if rc != 0:
        failures.append("notebooks (pytest exit code %d)" % rc)

    step("2/2 unit tests: pytest tests/")
    rc = run_cmd([py, "-m", "pytest", "tests/"] + worker_args(workers) + ["--durations=10"] + list(args), venv)
    if rc == 5:
        say("pytest collected no test in tests/: that is a failure")
    if rc != 0:
        failures.append("unit tests (pytest exit code %d)" % rc)

    step("summary")
    if failures:
        say("FAILED: " + "; ".join(failures))
        return 1
    say("all notebooks and tests passed")
    return 0


def cmd_setup(args):
    if args:
        raise SetupError("`setup` takes no arguments, got: %s" % " ".join(args))
    venv = setup()
    step("done")
    say("environment ready: %s" % venv)
    say("python3 run.py lab   opens the book;   python3 run.py test   runs everything")
    return 0


COMMANDS = {"setup": cmd_setup, "lab": cmd_lab, "test": cmd_test}


def main(argv):
    if not argv or argv[0] not in COMMANDS:
        wants_help = bool(argv) and argv[0] in ("-h", "--help", "help")
        (sys.stdout if wants_help else sys.stderr).write(__doc__.split("\n\n")[1] + "\n")
        return 0 if wants_help else 2
    try:
        return COMMANDS[argv[0]](argv[1:])
    except SetupError as e:
        sys.stderr.write("\n[run.py] ERROR: %s\n" % e)
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("\n[run.py] interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
