"""The code's shape: no module reaches into another package's private names."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("controllers", "microsim", "imitation", "benchmarks", "tests")


def _private_imports(path, own=None):
    """(line, what) for each import of a private name or module from another top-level package."""
    own = own or path.relative_to(ROOT).parts[0]
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            mod = node.module.split(".")
            if mod[0] not in PACKAGES or mod[0] == own:
                continue
            hidden = [p for p in mod[1:] if p.startswith("_") and not p.startswith("__")]
            hidden += [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
            if hidden:
                out.append((node.lineno, f"from {node.module} import {', '.join(a.name for a in node.names)}"))
        elif isinstance(node, ast.Import):
            for a in node.names:
                mod = a.name.split(".")
                if mod[0] in PACKAGES and mod[0] != own and any(p.startswith("_") for p in mod[1:]):
                    out.append((node.lineno, f"import {a.name}"))
    return out


def test_no_module_imports_a_private_name_of_another_package():
    bad = [f"{f.relative_to(ROOT)}:{line}: {what}"
           for pkg in PACKAGES for f in sorted((ROOT / pkg).rglob("*.py")) for line, what in _private_imports(f)]
    assert not bad, "private names imported across packages:\n" + "\n".join(bad)


def test_the_checker_sees_a_private_import(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("from microsim.simulate import _check_batch\nimport microsim._hidden\n"
                     "from imitation.dagger import _diff\n")
    assert [w for _, w in _private_imports(probe, own="imitation")] == [
        "from microsim.simulate import _check_batch", "import microsim._hidden"]


# ---- the hashed core and the layers above it (docs/architecture.md, "The hashed core") ----------

ABOVE = ("microsim.batch", "microsim.output", "microsim.cli", "microsim.envs")  # the folders above the core
OUTSIDE = ("imitation", "benchmarks", "tests")  # the packages above microsim


def _imports(path):
    """Every module an import statement of the file names (top level or inside a function)."""
    tree = ast.parse(path.read_text(), str(path))
    mods = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            mods.append(node.module)
            mods += [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            mods += [a.name for a in node.names]
    return mods


def _under(mod, prefixes):
    return any(mod == p or mod.startswith(p + ".") for p in prefixes)


def test_the_core_is_controllers_microsims_top_level_and_its_kernels():
    from microsim.jit_cache import core_files
    core = {f.relative_to(ROOT).as_posix() for f in core_files()}
    assert {"microsim/kernels/step.py", "microsim/simulate.py", "controllers/idm.py"} <= core
    for f in core:
        parts = f.split("/")
        assert parts[0] == "controllers" or len(parts) == 2 or parts[1] == "kernels", f
    assert not core & {"microsim/output/plots.py", "microsim/cli/main.py", "microsim/batch/sweep.py",
                       "microsim/envs/vector.py", "microsim/__main__.py", "tests/reference.py"}


def test_the_core_imports_nothing_above_it():
    from microsim.jit_cache import core_files
    bad = [f"{f.relative_to(ROOT)}: {m}" for f in core_files() for m in _imports(f)
           if _under(m, ABOVE + OUTSIDE) or (f.parts[-2] == "controllers" and _under(m, ("microsim",)))]
    assert not bad, "the hashed core imports from above it:\n" + "\n".join(bad)


def test_state_imports_no_kernel():
    assert not [m for m in _imports(ROOT / "microsim" / "state.py") if _under(m, ("microsim.kernels",))]


def test_a_kernel_above_the_core_imports_only_the_core():
    # numba's own check of a kernel's file keeps it current only if every file it depends on is hashed
    for pkg in ABOVE:
        for f in sorted((ROOT / pkg.replace(".", "/")).rglob("*.py")):
            if "@kernel" not in f.read_text():
                continue
            bad = [m for m in _imports(f) if _under(m, ("microsim", "controllers")) and _under(m, ABOVE)]
            assert not bad, f"{f.relative_to(ROOT)} defines a kernel but imports {bad}"


def _copy_tree(tmp_path):
    import shutil
    for pkg in ("controllers", "microsim"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def test_source_hash_ignores_presentation_and_cli_and_follows_the_math(tmp_path):
    from microsim.jit_cache import source_hash, tree_hash
    root = _copy_tree(tmp_path)
    h0 = tree_hash(root)
    assert h0 == source_hash()
    for f in ("microsim/output/plots.py", "microsim/output/table.py", "microsim/cli/main.py",
              "microsim/cli/tool.py", "microsim/batch/sweep.py", "microsim/batch/engine.py", "microsim/envs/render.py"):
        p = root / f
        p.write_text(p.read_text().replace('"""', '"""An edited label. ', 1))
        assert tree_hash(root) == h0, f"editing {f} changed the source hash"
    (root / "microsim" / "output" / "new_figure.py").write_text("LABEL = 'speed [m/s]'\n")
    assert tree_hash(root) == h0, "a new presentation module changed the source hash"
    math_edits = (("microsim/kernels/integrate.py", "0.5 * acc", "0.25 * acc"),
                  ("controllers/idm.py", "(2.0 * math", "(3.0 * math"),
                  ("microsim/accumulators.py", "VEH_UPDATES = 14", "VEH_UPDATES = 15"))
    for f, old, new in math_edits:
        p = root / f
        text = p.read_text()
        assert old in text, (f, old)
        p.write_text(text.replace(old, new, 1))
        h1 = tree_hash(root)
        assert h1 != h0, f"editing the math of {f} left the source hash unchanged"
        p.write_text(text)
        assert tree_hash(root) == h0


def test_the_simulator_and_its_envs_import_without_torch():
    import subprocess
    import sys
    code = ("import sys; sys.modules['torch'] = None\n"  # any `import torch` now raises ImportError
            "import microsim, microsim.simulate, microsim.envs, microsim.envs.vector, microsim.cli.main, "
            "microsim.batch.runs, microsim.batch.sweep, microsim.output.plots\n"
            "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_imitation_without_torch_says_which_extra_in_one_line(tmp_path):
    import subprocess
    import sys
    code = ("import sys; sys.modules['torch'] = None\n"
            "from imitation.cli import main\n"
            f"sys.exit(main(['train', '--set', 'dagger.epochs=1', '--out', {str(tmp_path / 'run')!r}]))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr.count("\n") == 1 and "[imitation]" in r.stderr and "torch" in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()
