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
