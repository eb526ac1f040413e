"""The package's layering (docs/api.md): imports only point down or sideways, and never in a circle.

Every relative import counts, those inside functions too: a cycle hidden in a
function is still a cycle.
"""

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import gtauav_build

ROOT = Path(gtauav_build.__file__).parent
LAYERS = [
    {"errors", "log", "version", "orphans", "cores", "memory"},
    {"tables", "geo", "cluster"},
    {"tiles"},
    {"dataset"},
    {"pairing", "learn", "encode"},
    {"evaluate"},
    {"matching", "locate", "synth", "interop", "quality", "viz"},
    {"bench", "pipeline"},
    {"cli"},
]
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}


def package_imports() -> dict[str, set[str]]:
    """Top-level part -> the top-level parts it imports (relative imports only)."""
    edges: dict[str, set[str]] = {}
    for f in ROOT.rglob("*.py"):
        parts = f.relative_to(ROOT).with_suffix("").parts
        if parts == ("__init__",):
            continue  # the package root exposes the API lazily; it is nobody's dependency
        src = parts[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = list(parts[:-1])[: len(parts) - node.level]
                target = base + [m for m in (node.module or "").split(".") if m]
                for name in ([target[0]] if target else [a.name for a in node.names]):
                    if name != src:
                        edges.setdefault(src, set()).add(name)
    return edges


def test_every_part_has_a_layer():
    parts = {p.stem if p.is_file() else p.name for p in ROOT.iterdir()
             if (p.suffix == ".py" and p.stem != "__init__") or (p.is_dir() and (p / "__init__.py").exists())}
    assert parts == set(LAYER), parts ^ set(LAYER)


def test_imports_point_down_or_sideways():
    wrong = [(a, b) for a, bs in package_imports().items() for b in bs if LAYER[b] > LAYER[a]]
    assert not wrong, wrong


def cycles(edges: dict[str, set[str]]) -> list[str]:
    """Every back edge a depth-first walk of ``edges`` meets, as the cycle it closes ("a -> b -> a")."""
    found, state = [], {}

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                found.append(" -> ".join(path[path.index(nxt):] + [node, nxt]) if nxt in path else f"{node} -> {nxt}")
            elif nxt not in state:
                visit(nxt, path + [node])
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [])
    return found


def test_no_import_cycle():
    assert not cycles(package_imports())


# Forked per module from one interpreter that has loaded these light libraries (and no heavy one) once: what a
# module loads on import is then what it brings beyond them, as in a fresh interpreter, without a fresh numpy and
# pyarrow for each of the modules probed; a child answers at its first heavy import, before loading it.
PROBE = """
import importlib, json, os, sys
heavy = tuple(json.loads(sys.argv[1]))
for light in ("numpy", "pyarrow", "pyarrow.parquet", "pyarrow.compute", "shapely", "click", "tqdm", "scipy"):
    importlib.import_module(light)
assert not any(k in sys.modules for k in heavy), "a light library loaded a heavy one"
loads = {}
for name in sys.argv[2:]:
    read, write = os.pipe()
    child = os.fork()
    if child == 0:
        os.close(read)

        class Tripwire:  # the first heavy import answers: no need to load torch to know that it would be loaded
            def find_spec(self, fullname, path=None, target=None):
                if fullname.split(".")[0] in heavy:
                    os.write(write, b"1")
                    os._exit(0)

        sys.meta_path.insert(0, Tripwire())
        importlib.import_module(name)
        os.write(write, b"1" if any(k in sys.modules for k in heavy) else b"0")
        os._exit(0)
    os.close(write)
    with os.fdopen(read, "rb") as answer:
        got = answer.read()
    _, status = os.waitpid(child, 0)
    if status or got not in (b"0", b"1"):
        sys.exit(f"importing {name} failed")
    loads[name] = got == b"1"
print(json.dumps(loads))
"""


def test_imports_inside_functions_are_only_the_heavy_ones():
    """Imports sit at the top of a module; only torch, timm, rasterio, pyproj, OpenCV, Pillow,
    matplotlib, numba and dask.distributed (and the package's modules that load one of them on import) wait for the function that
    needs them, so `gtauav pair` or `gtauav tile` never loads torch. A module that is not one of those
    is imported (PROBE) to see what it loads."""
    heavy = ("torch", "timm", "rasterio", "pyproj", "cv2", "PIL", "matplotlib", "safetensors", "sklearn", "faiss",
             "numba", "distributed")  # the last is an optional extra: loaded only with --dask
    lazy = set()
    for f in ROOT.rglob("*.py"):
        parts = f.relative_to(ROOT).with_suffix("").parts
        if parts[0] == "cli" or parts == ("__init__",):
            continue  # the CLI and the package root load everything lazily, on purpose: a fast --help
        tree = ast.parse(f.read_text())
        for fn in [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]:
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    lazy.update((a.name, f.name) for a in node.names)
                elif isinstance(node, ast.ImportFrom):
                    base = ["gtauav_build", *parts[:-1]][: len(parts) + 1 - node.level] if node.level else []
                    lazy.add((".".join(base + ([node.module] if node.module else [])), f.name))
    probed = sorted({m for m, _ in lazy if m.split(".")[0] not in heavy})
    r = subprocess.run([sys.executable, "-c", PROBE, json.dumps(heavy), *probed], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    loads = json.loads(r.stdout)
    assert sorted(loads) == probed
    light = sorted((f, m) for m, f in lazy if m in loads and not loads[m])
    assert not light, f"imports inside functions that load nothing heavy (move them to the top): {light}"


def _functions():
    for f in sorted(ROOT.rglob("*.py")):
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield f.relative_to(ROOT), node


def _code_lines(fn) -> int:
    """A function's lines, its docstring left out (the Args/Returns a long signature needs is not code)."""
    first = fn.body[0]
    doc = isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str)
    return fn.end_lineno - fn.lineno + 1 - ((first.end_lineno - first.lineno + 1) if doc else 0)


def test_no_function_is_over_60_lines():
    long = [f"{f}:{n.lineno} {n.name} ({_code_lines(n)} lines)" for f, n in _functions() if _code_lines(n) > 60]
    assert not long, long


def test_public_functions_of_more_than_two_parameters_document_them():
    """Args (and Returns / Raises where they apply) in the docstring of every public function or method of a
    public class, outside the thin CLI, that takes more than two parameters."""
    missing = []
    for f in sorted(ROOT.rglob("*.py")):
        if f.relative_to(ROOT).parts[0] == "cli":
            continue
        tree = ast.parse(f.read_text())
        for node in tree.body:
            members = [n for n in node.body if isinstance(n, ast.FunctionDef)] if (
                isinstance(node, ast.ClassDef) and not node.name.startswith("_")) else []
            for fn in [node, *members]:
                if not isinstance(fn, ast.FunctionDef) or fn.name.startswith("_"):
                    continue
                a = fn.args
                params = [p for p in a.posonlyargs + a.args + a.kwonlyargs if p.arg not in ("self", "cls")]
                if len(params) > 2 and "Args:" not in (ast.get_docstring(fn) or ""):
                    missing.append(f"{f.relative_to(ROOT)}:{fn.lineno} {fn.name}")
    assert not missing, missing


def module_imports() -> dict[str, set[str]]:
    """Module (dotted, within the package) -> the package modules it imports, relative imports only, those
    inside functions too."""
    modules = {".".join(f.relative_to(ROOT).with_suffix("").parts) for f in ROOT.rglob("*.py")}
    edges: dict[str, set[str]] = {}
    for f in ROOT.rglob("*.py"):
        parts = list(f.relative_to(ROOT).with_suffix("").parts)
        name = ".".join(parts)
        package = parts[:-1] if parts[-1] != "__init__" else parts[:-1]
        for node in ast.walk(ast.parse(f.read_text())):
            if not (isinstance(node, ast.ImportFrom) and node.level):
                continue
            base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
            target = base + [m for m in (node.module or "").split(".") if m]
            for alias in node.names:  # `from . import x` names a module; `from .m import f` the module m
                full = ".".join(target + [alias.name])
                dep = full if full in modules else ".".join(target)
                dep = dep if dep in modules else dep + ".__init__"
                if dep in modules and dep != name:
                    edges.setdefault(name, set()).add(dep)
    return edges


def test_no_import_cycle_inside_a_room():
    """#38: no two modules of one part import each other, even through others or inside functions (a cycle
    hidden in a function is still one: its order of initialisation decides whether the import works)."""
    found = cycles(module_imports())
    assert not found, found


def _is_command_or_kernel(fn) -> bool:
    """A click command (its parameters are its options) or a compiled kernel (numba passes arrays, not objects)."""
    names = [ast.unparse(d.func if isinstance(d, ast.Call) else d) for d in fn.decorator_list]
    return any(n.endswith(".command") or n.split(".")[-1] in ("_jit", "_inline", "njit", "jit") for n in names)


def test_no_function_takes_more_than_12_parameters():
    """#38: a long signature is a missing options object (docs/api.md); click commands and numba kernels are
    exempt."""
    wide = []
    for f, fn in _functions():
        a = fn.args
        n = len([p for p in a.posonlyargs + a.args + a.kwonlyargs if p.arg not in ("self", "cls")])
        if n > 12 and not _is_command_or_kernel(fn):
            wide.append(f"{f}:{fn.lineno} {fn.name} ({n} parameters)")
    assert not wide, wide


def test_the_label_thresholds_are_written_once():
    """#38: GTA-UAV's 0.39 / 0.14 are tables/labels.py's Thresholds defaults; options and dataclasses read them."""
    spelled = [f"{f}:{node.lineno}" for f in sorted(ROOT.rglob("*.py")) if f.relative_to(ROOT) != Path("tables/labels.py")
               for node in ast.walk(ast.parse(f.read_text()))
               if isinstance(node, ast.Constant) and not isinstance(node.value, bool) and node.value in (0.39, 0.14)]
    assert not spelled, spelled


def _code_strings(tree):
    """(line, text) of every string constant that code builds: docstrings, help= / epilog= text and the CLI's
    *EXAMPLES* pages left out (they teach the names, they do not open the files)."""
    prose = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and body:
            if isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                prose.add(id(body[0].value))
        text = None
        if isinstance(node, ast.keyword) and node.arg in ("help", "epilog"):
            text = node.value
        elif isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and "EXAMPLES" in t.id for t in node.targets):
            text = node.value
        if text is not None:
            prose.update(id(sub) for sub in ast.walk(text))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in prose:
            yield node.lineno, node.value


def _spelled(names, owners, whole_only: bool) -> list[str]:
    """Where a string in code spells one of ``names`` outside the ``owners`` modules: anywhere in the string, or
    (``whole_only``) as the whole string."""
    word = re.compile(r"(?<![\w.-])(" + "|".join(map(re.escape, names)) + r")(?![\w-])")
    found = []
    for f in sorted(ROOT.rglob("*.py")):
        rel = f.relative_to(ROOT).as_posix()
        if rel in owners:
            continue
        for line, text in _code_strings(ast.parse(f.read_text())):
            hit = (text.strip("/") in names) if whole_only else word.search(text)
            if hit:
                found.append(f"{rel}:{line}: {text[:60]!r}")
    return found


def test_run_file_names_are_spelled_only_by_their_owner():
    """#38: every file of a run folder (metrics.json, localized.parquet, index.json, ...) is named once, in
    tables/reports.py; writers, readers and the CLI's echoes take the name from there."""
    from gtauav_build.tables.reports import RUN_FOLDERS

    names = {n for folder in RUN_FOLDERS.values() for n in folder.names if "." in n}
    names -= {"tiles.parquet"}  # the index's copy of the dataset's tiles table: the dataset test below covers it
    assert {"metrics.json", "localized.parquet", "fixes.parquet", "index.json", "runs.parquet"} <= names
    found = _spelled(sorted(names), {"tables/reports.py"}, whole_only=False)
    assert not found, f"spell these with tables/reports.py's constants: {found}"


def test_dataset_table_paths_are_spelled_only_by_the_format():
    """#38: a path to a dataset table (pairs.parquet, drone/renders.parquet, dataset.json) is built from
    tables/format.py (Dataset.table_path) or tables/manifest.py, never from a literal. Error messages may still
    name a table in their prose."""
    from gtauav_build.tables.format import TABLES
    from gtauav_build.tables.manifest import MANIFEST_NAME

    names = {fmt.file for fmt in TABLES.values()} | {Path(fmt.file).name for fmt in TABLES.values()} | {MANIFEST_NAME}
    owners = {"tables/format.py", "tables/manifest.py", "tables/reports.py"}  # reports.py: the index's tiles.parquet
    found = _spelled(names, owners, whole_only=True)
    assert not found, f"build these paths with Dataset.table_path / tables/format.py: {found}"


def test_each_top_level_command_has_its_own_cli_module():
    """#38: `gtauav X` lives in cli/X.py (eval in evaluate.py, import in importer.py: Python's words), one
    command or group a module; the modules no command names are the CLI's shared parts."""
    from gtauav_build.cli.main import cli

    module_of = {"eval": "evaluate", "import": "importer"}
    homes = {name: cmd.callback.__module__ for name, cmd in cli.commands.items()}
    wrong = {name: home for name, home in homes.items() if home != f"gtauav_build.cli.{module_of.get(name, name)}"}
    assert not wrong, wrong
    shared = {f.stem for f in (ROOT / "cli").glob("*.py")} - {h.rsplit(".", 1)[1] for h in homes.values()}
    assert shared == {"__init__", "__main__", "main", "options"}, shared


def _kernel_sources_needed(path: Path) -> set[str]:
    """The package files whose names a module's compiled (numba) functions use: what they compile in."""
    tree = ast.parse(path.read_text())
    imported = {}  # name -> the file it comes from
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level:
            base = path.parent
            for _ in range(node.level - 1):
                base = base.parent
            target = base.joinpath(*(node.module or "").split(".")).with_suffix(".py")
            for alias in node.names:
                imported[alias.asname or alias.name] = target
    needed = set()
    for fn in ast.walk(tree):
        if isinstance(fn, ast.FunctionDef) and any(re.search(r"_jit|_inline|njit", ast.unparse(d))
                                                   for d in fn.decorator_list):
            used = {n.id for n in ast.walk(fn) if isinstance(n, ast.Name)}
            needed |= {str(imported[n].relative_to(path.parent)) for n in used & imported.keys()
                       if imported[n].is_file() and imported[n].parent == path.parent}
    return needed


def test_cached_kernels_record_the_files_they_compile_in():
    """numba's cache is keyed on a function's own file: a module whose cached kernels compile in kernels or
    constants of a sibling file lists that file in KERNEL_SOURCES with its digest, so a change there changes this
    file too (else an edit of heightfield.py kept march_grid's old compiled walk, up to 17 m off)."""
    import hashlib
    import importlib

    checked = 0
    for path in sorted(ROOT.rglob("*.py")):
        if "cache=True" not in path.read_text():
            continue
        needed = _kernel_sources_needed(path)
        module = importlib.import_module("gtauav_build." + ".".join(path.relative_to(ROOT).with_suffix("").parts))
        recorded = getattr(module, "KERNEL_SOURCES", {})
        assert needed <= recorded.keys(), f"{path}: KERNEL_SOURCES must list {sorted(needed - recorded.keys())}"
        for name, digest in recorded.items():
            now = hashlib.sha256((path.parent / name).read_bytes()).hexdigest()[:16]
            assert digest == now, f"{path}: KERNEL_SOURCES[{name!r}] is {digest}, the file is now {now}: update it"
            checked += 1
    assert checked >= 3
