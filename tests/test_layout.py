"""The package's layout rules (issue 11): no import cycles between the
private modules, no intra-package imports hidden inside functions (outside
the command line and the plots), and a public API of `X as X` re-exports."""

import ast
import collections
import os

import valvejax as vj

PKG = os.path.dirname(os.path.abspath(vj.__file__))


def _modules():
    out = {}
    for d, _, fs in os.walk(PKG):
        for f in fs:
            if f.endswith(".py"):
                p = os.path.join(d, f)
                rel = "valvejax." + os.path.relpath(p, PKG)[:-3].replace(os.sep, ".")
                out[rel.removesuffix(".__init__")] = p
    return out


def _graph(mods):
    g = collections.defaultdict(set)
    for m, p in mods.items():
        tree = ast.parse(open(p, encoding="utf-8").read())
        is_pkg = p.endswith("__init__.py")
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = m.split(".") if is_pkg else m.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
                for a in node.names:
                    cand = f"{target}.{a.name}"
                    t = cand if cand in mods else target
                    if t in mods and t != m and t != "valvejax" and m != "valvejax":
                        g[m].add(t)
    return g


def test_no_import_cycles():
    g = _graph(_modules())
    state, cycles = {}, []

    def visit(n, stack):
        state[n] = 1
        for t in sorted(g[n]):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t, stack + [t])
        state[n] = 2

    for n in sorted(list(g)):
        if n not in state:
            visit(n, [n])
    assert not cycles, cycles


def test_no_intra_package_imports_inside_functions():
    hidden = []
    for m, p in _modules().items():  # the command line and the figures included
        tree = ast.parse(open(p, encoding="utf-8").read())
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("valvejax")):
                        hidden.append(f"{m}:{node.lineno}")
    assert not hidden, hidden


def test_public_api_is_reexported_as_itself():
    tree = ast.parse(open(os.path.join(PKG, "__init__.py"), encoding="utf-8").read())
    bad = []
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level:
            for a in node.names:
                if not a.name.startswith("_") and a.asname != a.name:
                    bad.append(a.name)
    assert not bad, bad
    for name in ("simulate", "fit", "fit_many", "compare", "diagnose", "optimise", "recommend", "characteristics"):
        assert callable(getattr(vj, name)), name


def test_old_names_are_deprecated_aliases():
    import warnings

    for old, new in (("optimise_dither", "optimise"), ("compare_model", "compare"),
                     ("diagnose_effects", "diagnose"), ("valve_characteristics", "characteristics")):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            assert getattr(vj, old) is getattr(vj, new)
        assert any(issubclass(x.category, DeprecationWarning) for x in w), old


def test_version_comes_from_the_package_metadata():
    import importlib.metadata

    assert vj.__version__ == importlib.metadata.version("valvejax")


def _public_objects():
    """The public functions and classes re-exported by valvejax/__init__.py
    (deprecated aliases are reached through `__getattr__` and are not in it)."""
    import inspect

    tree = ast.parse(open(os.path.join(PKG, "__init__.py"), encoding="utf-8").read())
    names = [a.asname for node in tree.body if isinstance(node, ast.ImportFrom) and node.level
             for a in node.names if a.asname == a.name and not a.name.startswith("_")]
    out = {}
    for n in names:
        o = getattr(vj, n)
        if inspect.isfunction(o) or inspect.isclass(o):
            out[n] = o
    return out


def test_public_names_document_their_arguments():
    import inspect

    missing = []
    for n, o in _public_objects().items():
        if inspect.isfunction(o) and not inspect.signature(o).parameters:
            continue
        if "**Arguments:**" not in (inspect.getdoc(o) or ""):
            missing.append(n)
    assert not missing, f"public names without an **Arguments:** docstring section: {sorted(missing)}"


def test_public_functions_are_annotated():
    import inspect

    bad = []
    for n, o in _public_objects().items():
        if not inspect.isfunction(o):
            continue
        sig = inspect.signature(o)
        params = [p.name for p in sig.parameters.values() if p.name != "self"
                  and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD) and p.annotation is inspect.Parameter.empty]
        if params:
            bad.append(f"{n}({', '.join(params)})")
        if sig.return_annotation is inspect.Signature.empty:
            bad.append(f"{n} -> ?")
    assert not bad, f"public functions with unannotated parameters or return: {bad}"
