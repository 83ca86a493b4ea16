"""mvreg's layout is its architecture: every module imports, no import circles (lazy, in-function imports
included), and the floors of docs/design.md hold; and nothing outside warp_drr sets the renderer's module
state."""

import ast
import importlib
import inspect
from pathlib import Path

import pytest

import mvreg

ROOT = Path(mvreg.__file__).parent


def _module_name(path: Path) -> str:
    parts = ["mvreg", *path.relative_to(ROOT).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _imports(name: str, path: Path) -> set[str]:
    """The mvreg modules ``name`` imports anywhere in its body (an imported package counts as its
    ``__init__``; ``from pkg import sub`` counts as the submodule when ``sub`` is one)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == "mvreg")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "mvreg":
                continue
            subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in MODULES]
            found.update(subs)
            if len(subs) < len(node.names):
                found.add(target)
    found.discard(name)
    unknown = found - set(MODULES)
    assert not unknown, f"{name} imports modules that do not exist: {sorted(unknown)}"
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


@pytest.mark.parametrize("name", sorted(n for n in MODULES if not n.endswith("__main__")))
def test_every_module_imports(name):
    importlib.import_module(name)


def test_no_import_circles():
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    circles = []

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(GRAPH[node]):
            if state.get(nxt) == 1:
                circles.append(path[path.index(nxt) :] + [nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for name in sorted(GRAPH):
        if name not in state:
            visit(name, [name])
    assert not circles, "import circles: " + "; ".join(" -> ".join(c) for c in circles)


def test_the_walk_finds_circles(tmp_path):
    """The graph walk above sees lazy imports: the register ↔ simulate circle it once had would show."""
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from .register import load_checkpoint\n")
    assert _imports("mvreg.simulate", src) == {"mvreg.register"}


#: The commands (packages with a ``__main__``) and the other commands whose engines each may use.
COMMANDS = {"train": set(), "register": set(), "simulate": set(), "evaluate": {"register", "simulate"}}


def _is_cli(name: str) -> bool:
    """Command-line modules: argparse glue and entry points."""
    last = name.rpartition(".")[2]
    return name in ("mvreg._cli", "mvreg.report") or last in ("cli", "options", "__main__")


def _command(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in COMMANDS else None


def test_no_module_below_the_command_line_imports_it():
    bad = [
        f"{name} -> {dep}"
        for name, deps in GRAPH.items()
        # A command package's __init__ hands out its own command line lazily (module __getattr__).
        if not _is_cli(name) and name != f"mvreg.{_command(name)}"
        for dep in deps
        if _is_cli(dep)
    ]
    assert not bad, "modules importing a command line: " + "; ".join(bad)


def test_the_floors_hold():
    """The lower floors (the method's pieces, data, images, io) never import a command; a command uses only
    its own modules and the engines of the commands below it (:data:`COMMANDS`)."""
    bad = []
    for name, deps in GRAPH.items():
        if name == "mvreg.__main__":  # ``python -m mvreg`` is ``python -m mvreg.train``
            continue
        own = _command(name)
        allowed = set() if own is None else {own} | COMMANDS[own]
        bad += [f"{name} -> {dep}" for dep in deps if _command(dep) is not None and _command(dep) not in allowed]
    assert not bad, "imports across the floors: " + "; ".join(bad)


def test_the_engines_import_without_their_command_lines():
    import subprocess
    import sys

    code = (
        "import sys, mvreg.train, mvreg.register, mvreg.evaluate, mvreg.simulate\n"
        "print(sorted(m for m in sys.modules if m.startswith('mvreg') and "
        "(m.rpartition('.')[2] in ('cli', 'options') or m == 'mvreg._cli')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_no_module_over_500_lines_without_a_reason():
    """A module over 500 lines says why in its docstring (a line starting ``Over 500 lines:``)."""
    long = [
        name
        for name, path in MODULES.items()
        if len(path.read_text(encoding="utf-8").splitlines()) > 500
        and "Over 500 lines:" not in (ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or "")
    ]
    assert not long, f"modules over 500 lines with no reason given: {long}"


def _private_imports(path: Path, label: str) -> list[str]:
    """``from <mvreg module> import _name`` in a file: a name another file uses is public to its package."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").split(".")[0] == "mvreg"):
            found += [f"{label}:{node.lineno} {a.name}" for a in node.names
                      if a.name.startswith("_") and not a.name.startswith("__")]
    return found


def test_no_underscore_name_is_imported_across_files():
    bad = [hit for name, path in MODULES.items() for hit in _private_imports(path, name)]
    assert not bad, "private names imported from another file: " + "; ".join(bad)


def test_the_private_import_rule_sees_relative_and_absolute_imports(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("from .loop import _judge, ok\nfrom mvreg.train import _Budget, __version__\nfrom os import _exit\n")
    assert [hit.rsplit(" ", 1)[1] for hit in _private_imports(src, "m")] == ["_judge", "_Budget"]


def _defined_in(module: str) -> set[str]:
    """Names a module defines itself (functions, classes, assignments), not what it imports."""
    names = set()
    for node in ast.parse(MODULES[module].read_text(encoding="utf-8")).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                if isinstance(t, ast.Name):
                    names.add(t.id)
    return names


PACKAGES = sorted(n for n, p in MODULES.items() if p.name == "__init__.py" and n != "mvreg")


@pytest.mark.parametrize("package", PACKAGES)
def test_a_package_exports_only_its_own_names(package):
    """Every name in a package's ``__all__`` is defined in the package, in its ``__init__`` or one of its own
    modules: never a re-export of another package's name."""
    mod = importlib.import_module(package)
    own = set().union(*(_defined_in(m) for m in MODULES if m == package or m.startswith(package + ".")))
    foreign = []
    for name in getattr(mod, "__all__", []):
        home = getattr(getattr(mod, name), "__module__", None)
        if home is None:  # a constant: defined by an assignment in the package
            ok = name in own
        else:
            ok = home == package or home.startswith(package + ".")
        if not ok:
            foreign.append(f"{name} (from {home})")
    assert not foreign, f"{package} re-exports other packages' names: {', '.join(foreign)}"


#: The code around warp_drr: the library's users in this repository, which set its state only through its API.
REPO = ROOT.parent
WARP_DRR_USERS = ("mvreg", "benchmarks", "tests")


def _in_warp_drr(dotted: str) -> bool:
    return dotted.split(".")[0] == "warp_drr"


def _warp_drr_names(tree: ast.AST) -> dict[str, str]:
    """The names a file binds to warp_drr or to something in it: local name -> dotted path."""
    names = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if _in_warp_drr(a.name):
                    names[a.asname or "warp_drr"] = a.name if a.asname else "warp_drr"
        elif isinstance(node, ast.ImportFrom) and not node.level and _in_warp_drr(node.module or ""):
            for a in node.names:
                names[a.asname or a.name] = f"{node.module}.{a.name}"
    return names


def _warp_drr_path(node: ast.AST, names: dict[str, str]) -> str | None:
    """The dotted warp_drr path an expression like ``_autograd.X`` names, or None."""
    attrs = []
    while isinstance(node, ast.Attribute):
        attrs.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name) and node.id in names:
        return ".".join([names[node.id], *reversed(attrs)])
    return None


def _targets(node: ast.AST):
    for t in node.targets if isinstance(node, (ast.Assign, ast.Delete)) else [node.target]:
        yield from _targets_of(t)


def _targets_of(t: ast.AST):
    if isinstance(t, (ast.Tuple, ast.List)):
        for e in t.elts:
            yield from _targets_of(e)
    elif isinstance(t, ast.Starred):
        yield from _targets_of(t.value)
    else:
        yield t


def _current_value(path: str):
    """What ``path`` (``warp_drr.mod.name``) is now: the attribute of the longest importable module prefix."""
    parts = path.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr, None)
        return obj
    return None


def _setattr_target(args: list, names: dict[str, str]) -> str | None:
    """The warp_drr path that ``setattr(obj, "name", v)`` or ``monkeypatch.setattr("pkg.mod.name", v)`` sets
    (None: not warp_drr's)."""
    first = args[0]
    if isinstance(first, ast.Constant) and isinstance(first.value, str):
        return first.value if _in_warp_drr(first.value) else None
    owner = _warp_drr_path(first, names)
    name = args[1].value if len(args) > 1 and isinstance(args[1], ast.Constant) else "?"
    return f"{owner}.{name}" if owner else None


def _warp_drr_state_set(path: Path, label: str) -> list[str]:
    """Where a file sets an attribute of warp_drr's modules (or of what they define): assignments, ``del``,
    ``setattr``/``delattr`` and ``monkeypatch.setattr``. A monkeypatched *function* is allowed: a spy that
    pytest restores after the test is no state."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names = _warp_drr_names(tree)
    if not names:
        return []
    found = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Assign, ast.AugAssign, ast.AnnAssign, ast.Delete)):
            found += [(node.lineno, p, False) for t in _targets(node) if (p := _warp_drr_path(t, names))]
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            plain = isinstance(func, ast.Name) and func.id in ("setattr", "delattr")
            patch = isinstance(func, ast.Attribute) and func.attr in ("setattr", "delattr")
            if not (plain or patch):
                continue
            target = _setattr_target(node.args, names)
            if target:
                found.append((node.lineno, target, patch and func.attr == "setattr"))
    return [
        f"{label}:{line} {target}"
        for line, target, restored in sorted(found)
        if not (restored and inspect.isfunction(_current_value(target)))
    ]


def test_no_state_of_warp_drr_is_set_from_outside_it():
    """warp_drr's tuning is ``warp_drr.settings.override(...)``; no module of the repository assigns the
    renderer's module globals (caches, switches) from outside the package."""
    bad = [
        hit
        for folder in WARP_DRR_USERS
        for path in sorted((REPO / folder).rglob("*.py"))
        for hit in _warp_drr_state_set(path, str(path.relative_to(REPO)))
    ]
    assert not bad, "warp_drr state set from outside it (use warp_drr.settings.override): " + "; ".join(bad)


def test_the_warp_drr_state_rule_sees_every_way_to_set_it(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "import warp_drr\n"
        "import warp_drr._autograd as A\n"
        "from warp_drr import _autograd, functional\n"
        "warp_drr._autograd.ORDER_RAYS = 'never'\n"
        "A.CUDA_BLOCK_DIM += 1\n"
        "_autograd.X, other = 1, 2\n"
        "setattr(_autograd, 'QUIET_WARP', False)\n"
        "del warp_drr.DRR.forward\n"
        "drr = warp_drr.DRR\n"
        "drr.check = False\n"  # a local name, not the package: out of the rule's sight, as any alias
        "def test(monkeypatch):\n"
        "    monkeypatch.setattr(_autograd, 'CACHE', {})\n"
        "    monkeypatch.setattr('warp_drr.settings.X', 1)\n"
        "    monkeypatch.setattr(functional, 'project', print)\n"  # a function spy, restored after the test
    )
    assert [hit.split(" ")[1] for hit in _warp_drr_state_set(src, "m")] == [
        "warp_drr._autograd.ORDER_RAYS",
        "warp_drr._autograd.CUDA_BLOCK_DIM",
        "warp_drr._autograd.X",
        "warp_drr._autograd.QUIET_WARP",
        "warp_drr.DRR.forward",
        "warp_drr._autograd.CACHE",
        "warp_drr.settings.X",
    ]


# -- registration settings: the schema is the command line ---------------------------------------------------


def _setting_paths(cls, prefix=""):
    """Every leaf setting of a (nested) registration config part, as ``(dotted path, default)``."""
    import dataclasses

    from mvreg.register.paths import _hints, _part_type

    part = cls()
    for f in dataclasses.fields(cls):
        sub = _part_type(_hints(cls)[f.name])
        value = getattr(part, f.name)
        if sub is not None and f.name != "levels":
            yield from _setting_paths(sub, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", value


def test_every_registration_setting_is_reachable_by_its_path():
    """A new registration option is one field of its part: ``--set`` and config files reach it by its path,
    with no table to update (each leaf set to its own default gives the same config)."""
    from mvreg.register import RegisterConfig, register_preset

    paths = dict(_setting_paths(RegisterConfig))
    assert {"local.optimizer.lr_rot", "local.similarity.measure", "global_search.grid.points",
            "retries.grid.keep", "checks.max_move_mm", "drr.intensity", "mode"} <= set(paths)  # fmt: skip
    # every stage present and every rule between parts satisfied (the partner stage: verified, independent views)
    rig = register_preset("rig", {"checks.verify_below": 0.5, "mode": "independent"})
    for path, default in paths.items():
        text = ",".join(str(x) for x in default) if isinstance(default, tuple) else str(default).lower() \
            if isinstance(default, bool) else str(default)  # fmt: skip
        if path == "local.levels":
            text = ",".join(f"{lv.factor}:{lv.share}:{lv.lr}" for lv in default)
        got = rig.with_settings({path: text})
        value = got
        for key in path.split("."):
            value = getattr(value, key)
        assert value == default, (path, value, default)  # the path reaches its field, from a string


def test_registration_flags_are_few_and_named_as_their_fields():
    """At most a dozen hand-written registration flags besides --preset and --set, each setting one path of the
    schema and named as that path's field (or as the part whose one value it sets)."""
    import argparse

    from mvreg.register import RegisterConfig
    from mvreg.register.options import FLAG_PATHS, add_register_options

    paths = dict(_setting_paths(RegisterConfig))
    assert len(FLAG_PATHS) <= 12, sorted(FLAG_PATHS)
    for flag, path in FLAG_PATHS.items():
        assert path in paths, (flag, path)
        assert flag in path.split("."), f"--{flag.replace('_', '-')} sets {path}: name it as its field"
    p = argparse.ArgumentParser()
    add_register_options(p)
    group = next(g for g in p._action_groups if g.title.startswith("fine registration"))
    flags = {a.dest for a in group._group_actions}
    assert flags == {"preset", "register_set", "register_file_set", *FLAG_PATHS}, flags  # file-set: hidden
