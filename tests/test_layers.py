"""The layers' import rules, checked over the AST (imports inside functions count too).

    core         abcrl/*.py, abcrl/envs/,    imports nothing else of abcrl
                 abcrl/kernels/
    net          abcrl/net/                  core
    files        abcrl/files/                core
    experiments  abcrl/experiments/          core, files
    services     services/ (abcrl.services)  core, net, files
    api          abcrl/api/                  core, net, files, experiments, services (the
                                             Python API; abcrl/__init__ reaches it lazily)
    cli          abcrl/cli/                  everything; imported by nothing but
                                             the console entry points (abcrl/__main__.py)

Run as a script on another checkout: ``python tests/test_layers.py ROOT``.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

ALLOWED = {
    "core": {"core"},
    "net": {"core", "net"},
    "files": {"core", "files"},
    "experiments": {"core", "files", "experiments"},
    "services": {"core", "net", "files", "services"},
    "api": {"core", "net", "files", "experiments", "services", "api"},
    "cli": {"core", "net", "files", "experiments", "services", "api", "cli"},
    "entry": {"cli"},
}


def layer(module: str) -> str:
    parts = module.split(".")
    if module == "abcrl.__main__":
        return "entry"
    sub = parts[1] if len(parts) > 1 else ""
    return sub if sub in ("cli", "api", "services", "experiments", "files", "net") else "core"


def modules(root: Path) -> dict[str, Path]:
    """Every module of the project by its import name (services install as abcrl.services)."""
    found = {}
    for base, prefix in ((root / "src" / "abcrl", "abcrl"), (root / "services", "abcrl.services")):
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(base).with_suffix("").parts
            if rel[-1] == "__init__":
                rel = rel[:-1]
            found[".".join((prefix, *rel))] = path
    return found


def imports(path: Path, module: str, known: set[str]) -> set[str]:
    """The project modules ``path`` imports, wherever the import statement stands."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            for a in node.names:  # `from abcrl import envs` imports the module abcrl.envs
                out.add(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base)
    return {m for m in out if m == "abcrl" or m.startswith("abcrl.")}


def violations(root: Path) -> list[str]:
    found = modules(root)
    bad = []
    for module, path in found.items():
        for target in sorted(imports(path, module, set(found))):
            if layer(target) not in ALLOWED[layer(module)]:
                bad.append(
                    f"{path.relative_to(root)}: {module} ({layer(module)}) imports {target} "
                    f"({layer(target)}); {layer(module)} may import only "
                    f"{', '.join(sorted(ALLOWED[layer(module)]))}"
                )
    return bad


def test_every_import_follows_the_layer_rules():
    assert violations(ROOT) == []


def test_the_check_sees_imports_inside_functions_and_relative_ones(tmp_path):
    core = tmp_path / "src" / "abcrl"
    (core / "net").mkdir(parents=True)
    (tmp_path / "services").mkdir()
    (core / "__init__.py").write_text("")
    (core / "net" / "__init__.py").write_text("")
    (core / "net" / "wire.py").write_text("def f():\n    from ..cli import main\n")
    (core / "solve.py").write_text("def g():\n    import abcrl.net.wire\n")
    (core / "cli.py").write_text("")
    found = violations(tmp_path)
    assert len(found) == 2, found
    assert "abcrl.net.wire (net) imports abcrl.cli (cli)" in found[0]
    assert "abcrl.solve (core) imports abcrl.net.wire (net)" in found[1]


def test_each_layer_is_a_folder():
    found = modules(ROOT)
    for module, path in found.items():
        kind = layer(module)
        if kind in ("cli", "experiments", "files", "net"):
            assert path.parent.name == kind, path
        elif kind == "services":
            assert ROOT / "services" in path.parents, path


if __name__ == "__main__":
    problems = violations(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT)
    print("\n".join(problems) or "no violations")
    sys.exit(1 if problems else 0)


def test_the_wheel_lists_every_package_folder():
    """pyproject's explicit package list missed abcrl.api and abcrl.kernels, so a
    `pip install .` (deploy/README.md) lacked the engine's kernels and the Python API
    (found by a helper); only the editable install had them."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"
    ])  # fmt: skip
    folders = {
        ".".join(("abcrl", *p.parent.relative_to(ROOT / "src" / "abcrl").parts))
        for p in (ROOT / "src" / "abcrl").rglob("__init__.py")
    } | {
        ".".join(("abcrl", "services", *p.parent.relative_to(ROOT / "services").parts))
        for p in (ROOT / "services").rglob("__init__.py")
    }
    assert listed == {f.removesuffix(".") for f in folders}
