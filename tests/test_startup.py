"""Start-up layering: what `import qsr_kinematics` and the light `qsrk` commands load (in fresh processes), and
the persistent JAX compilation cache. Behaviour, not timings (those are in docs/performance.md)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import experiments.simkitchen
import perception
import qsr_kinematics
import qsr_kinematics.qsrlib
from qsr_kinematics.compile_cache import ENV, cache_dir, enable_for_process

ROOT = Path(__file__).resolve().parents[1]
DATA1 = ROOT / "tests" / "data" / "qsrlib" / "data1.csv"
# what the light commands must not load (`qsrk` registers the perception commands: that package, lazily, is fine)
HEAVY = {"jax", "numpyro", "optax", "cv2", "onnxruntime", "scipy", "pandas"}


def _loaded_after(code: str) -> set[str]:
    """Top-level packages imported by running `code` in a fresh interpreter (it may exit via SystemExit)."""
    script = ("import sys\ntry:\n" + "".join(f"    {line}\n" for line in code.splitlines())
              + "except SystemExit:\n    pass\n"
              "sys.stdout.flush()\nsys.stderr.write('\\nMODULES ' + ' '.join(sorted({m.split('.')[0] "
              "for m in sys.modules})))\n")
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return set(proc.stderr.rsplit("MODULES ", 1)[1].split())


def _qsrk(argv: list[str]) -> str:
    return f"from qsr_kinematics.cli import main\nmain({argv!r})"


def test_import_qsr_kinematics_loads_no_heavy_dependency():
    loaded = _loaded_after("import qsr_kinematics, qsr_kinematics.qsrlib")
    assert not loaded & {*HEAVY, "perception"}, sorted(loaded & {*HEAVY, "perception"})


def test_import_perception_and_simkitchen_load_no_heavy_dependency():
    loaded = _loaded_after("import perception, experiments.simkitchen")
    assert not loaded & HEAVY, sorted(loaded & HEAVY)


@pytest.mark.parametrize("argv", [["--help"], ["filter", "--help"], ["overlay", "--help"]])
def test_help_loads_no_heavy_dependency(argv):
    loaded = _loaded_after(_qsrk(argv))
    assert not loaded & HEAVY, sorted(loaded & HEAVY)


@pytest.mark.parametrize("trace", ["csv", "json"])
def test_qsrk_qsrlib_loads_neither_jax_nor_pandas(tmp_path, trace):
    path = DATA1
    if trace == "json":
        from qsr_kinematics.qsrlib import load_trace, to_records

        path = tmp_path / "data1.json"
        path.write_text(json.dumps(to_records(load_trace(DATA1))))
    loaded = _loaded_after(_qsrk(["qsrlib", str(path), "--calculus", "qtccs"]))
    assert not loaded & HEAVY, sorted(loaded & HEAVY)


def test_qsrk_evaluate_loads_no_jax(tmp_path):
    table = tmp_path / "t.csv"
    table.write_text("sequence,t,subject,object,rcc\ns,0.0,a,b,DC\ns,0.25,a,b,PO\n")
    loaded = _loaded_after(_qsrk(["evaluate", "--pred", str(table), "--truth", str(table)]))
    assert not loaded & (HEAVY - {"pandas"}), sorted(loaded & HEAVY)


@pytest.mark.parametrize("package", [qsr_kinematics, qsr_kinematics.qsrlib, perception, experiments.simkitchen])
def test_lazy_exports_resolve_every_public_name(package):
    for name in package.__all__:
        assert getattr(package, name) is not None
        assert name in dir(package)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        package.nope  # noqa: B018


def test_cache_dir_follows_the_environment(tmp_path):
    assert cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "qsr-kinematics" / "jax"
    assert cache_dir({}) == Path("~/.cache/qsr-kinematics/jax").expanduser()
    assert cache_dir({ENV: str(tmp_path / "c")}) == tmp_path / "c"
    for off in ("0", "off", "False", ""):
        assert cache_dir({ENV: off, "XDG_CACHE_HOME": str(tmp_path)}) is None


def test_enable_for_process_sets_jax_environment_without_overriding_the_user():
    env = {ENV: "/somewhere/jax"}
    if "jax" not in sys.modules:  # the switch goes through jax.config once JAX is imported
        assert enable_for_process(env) == Path("/somewhere/jax")
        assert env["JAX_COMPILATION_CACHE_DIR"] == "/somewhere/jax"
    assert enable_for_process({ENV: "0"}) is None


def test_compilation_cache_second_filter_hits(tmp_path):
    """Two `qsrk filter` runs in fresh processes: the first writes the cache, the second compiles nothing that
    the first kept (JAX logs a persistent-cache hit and adds no entry)."""
    from qsr_kinematics import Model, qsrnet, random_params, sample_tracks, save_model, write_tracks

    model = Model(qsrnet(), random_params(qsrnet(), seed=0))
    save_model(model, tmp_path / "m.npz")
    write_tracks(sample_tracks(model, 2, 6, seed=1), tmp_path / "x.csv")
    cache = tmp_path / "cache"
    env = {**os.environ, ENV: str(cache), "JAX_LOG_COMPILES": "1"}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    argv = [sys.executable, "-m", "qsr_kinematics.cli", "filter", "--model", str(tmp_path / "m.npz"),
            "--tracks", str(tmp_path / "x.csv"), "--out", str(tmp_path / "p.csv")]
    first = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    entries = sorted(p.name for p in cache.iterdir())
    assert entries, "the first run wrote no cache entry"
    second = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stderr
    assert "Persistent compilation cache hit" in second.stderr
    assert sorted(p.name for p in cache.iterdir()) == entries


def test_public_name_wins_over_its_submodule_of_the_same_name():
    """perception.perceive is the function even when perception/perceive.py is imported first (lazily)."""
    code = ("from perception.perceive import camera_views\nimport perception\n"
            "assert callable(perception.perceive) and perception.perceive.__name__ == 'perceive'\n"
            "from perception import perceive\nassert perceive is perception.perceive")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr


def test_the_core_imports_neither_perception_nor_experiments():
    """Layering: qsr_kinematics/ is the library; perception/ and experiments/ build on it (their commands reach
    `qsrk` as entry points), never the reverse — checked on every import statement of the core's source."""
    import ast

    offenders = []
    for path in sorted((ROOT / "qsr_kinematics").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            offenders += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                          if n.split(".")[0] in ("perception", "experiments")]
    assert not offenders, offenders


def test_plugin_commands_come_from_entry_points():
    from qsr_kinematics.cli import build_parser, command_modules

    assert command_modules()[0] == "qsr_kinematics.qsrlib.cli"
    assert {"perception.cli", "experiments.simkitchen.cli"} <= set(command_modules())
    helptext = build_parser().format_help()
    assert "perceive" in helptext and "simulate" in helptext
