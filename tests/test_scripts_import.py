"""Every script in scripts/ imports: a benchmark whose import broke (a renamed helper) fails here, not when
someone next runs it. Importing runs no benchmark (each script's work is under `if __name__ == "__main__"`)."""

from __future__ import annotations

import contextlib
import importlib.util
import os
import sys
from pathlib import Path

import pytest

SCRIPTS = sorted((Path(__file__).resolve().parents[1] / "scripts").glob("*.py"))


@contextlib.contextmanager
def _environ_restored():
    """A script may set variables for its own process (train_splatfacto_cpu.py: TORCHDYNAMO_DISABLE)."""
    env = dict(os.environ)
    try:
        yield
    finally:
        for key in set(os.environ) - set(env):
            del os.environ[key]
        os.environ.update(env)


@pytest.mark.parametrize("path", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_script_imports(path, monkeypatch):
    monkeypatch.syspath_prepend(str(path.parent))
    name = f"_script_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, module)  # dataclasses look their module up there
    with _environ_restored():
        spec.loader.exec_module(module)


@pytest.mark.parametrize("path", SCRIPTS, ids=[p.name for p in SCRIPTS])
def test_script_help(path, monkeypatch, capsys):
    """`--help` prints and exits 0 (bench_fine.py's help once died in argparse on a '%' in a start's name)."""
    import runpy

    monkeypatch.syspath_prepend(str(path.parent))
    monkeypatch.setattr(sys, "argv", [str(path), "--help"])
    with _environ_restored(), pytest.raises(SystemExit) as exit_info:
        runpy.run_path(str(path), run_name="__main__")
    assert exit_info.value.code in (0, None)
    assert "usage" in capsys.readouterr().out.lower()
