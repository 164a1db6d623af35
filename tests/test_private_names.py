"""Private means private: no module of flash_jax imports another module's underscore names."""

import ast
from pathlib import Path

import flash_jax

PACKAGE = Path(flash_jax.__file__).resolve().parent


def _module_of(path: Path) -> list[str]:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def _imports(path: Path):
    """``(line, imported module parts, names)`` of every flash_jax-internal import of ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = _module_of(path)
    package = here if path.name == "__init__.py" else here[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                module = base + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == "flash_jax":
                module = node.module.split(".")
            else:
                continue
            yield node.lineno, module, [a.name for a in node.names], package
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "flash_jax":
                    yield node.lineno, alias.name.split("."), [], package


def _violations():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for line, module, names, package in _imports(path):
            where = f"{path.relative_to(PACKAGE.parent)}:{line}"
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            if private:
                found.append(f"{where} imports {private} from {'.'.join(module)}")
            # a private module (``_name.py``) is importable from its own package only
            for i, part in enumerate(module):
                if part.startswith("_") and not part.startswith("__"):
                    if module[:i] != package:
                        found.append(f"{where} imports the private module {'.'.join(module)}")
                    break
    return found


def test_no_module_imports_another_modules_private_names():
    assert _violations() == []


def test_the_scan_sees_a_private_import(tmp_path, monkeypatch):
    # the scanner itself: a planted violation is reported (so an empty list means something)
    pkg = tmp_path / "flash_jax"
    (pkg / "search").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "search" / "__init__.py").write_text("")
    (pkg / "search" / "_private.py").write_text("x = 1\n")
    (pkg / "search" / "a.py").write_text("from ._private import x\nfrom .b import _y, z\n")
    (pkg / "other.py").write_text("from .search._private import x\nfrom flash_jax.a import _q\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", pkg)
    found = _violations()
    assert any("search/a.py:2" in f and "_y" in f for f in found)
    assert any("other.py:1" in f and "private module" in f for f in found)
    assert any("other.py:2" in f and "_q" in f for f in found)
    assert not any("search/a.py:1" in f for f in found)  # its own package's private file
