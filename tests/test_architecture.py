"""The import rules of docs/architecture.md, read from the source with ``ast``.

Every import counts, inside functions and ``if TYPE_CHECKING:`` blocks too: a part that may not
import another may not name it at all. The cycle check follows the imports that run (type-only
ones left out) between the project's own modules.
"""

from __future__ import annotations

import ast
import graphlib
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("ma2t_pl", "datamodules", "callbacks")

# (part: a folder or a file, forbidden module prefixes, why) as docs/architecture.md states them
RULES: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("ma2t_pl/injection.py", ("ma2t_pl.", "datamodules", "callbacks", "lightning"),
     "the injection contract imports nothing of the project and no Lightning"),
    ("ma2t_pl/models", ("lightning", "ma2t_pl.adversary", "ma2t_pl.evaluation",
                        "ma2t_pl.lightning_module", "ma2t_pl.training_step", "callbacks"),
     "models are pure torch: never Lightning, the adversary or the trainer"),
    ("ma2t_pl/adversary", ("ma2t_pl.models", "ma2t_pl.evaluation", "ma2t_pl.metrics", "lightning",
                           "datamodules"),
     "the adversary knows no model, no data and no Lightning"),
    ("ma2t_pl/metrics", ("lightning", "ma2t_pl.models", "ma2t_pl.adversary"),
     "metrics are torchmetrics over batches and outputs: no Lightning, no model"),
    ("datamodules", ("ma2t_pl", "callbacks"),
     "the data sits below the library: it imports no model (nothing of ma2t_pl)"),
    ("callbacks", ("ma2t_pl.models", "ma2t_pl.adversary"),
     "callbacks know no particular model and no attack"),
    ("ma2t_pl/lightning_module.py", ("ma2t_pl.models",),
     "the training module knows no particular model"),
    ("ma2t_pl/training_step.py", ("ma2t_pl.models", "lightning"),
     "the training step is plain torch and knows no particular model"),
    ("ma2t_pl/evaluation", ("ma2t_pl.experiments", "ma2t_pl.closed_loop", "ma2t_pl.cli"),
     "the evaluation is below the experiments and the command line"),
)  # fmt: skip
CLI_USERS = ("ma2t_pl/__main__.py",)
# The reader side of datamodules/ reads any nuScenes dataroot and never imports the synthetic
# world, but for this one edge: the DataModule generates a default dataroot when given none.
WORLD = "datamodules/synthetic"
WORLD_EDGES = (("datamodules/datamodule.py", "datamodules.synthetic.generate"),)


def imported(tree: ast.AST, module: str, is_package: bool) -> Iterator[tuple[int, str]]:
    """(line, absolute module name) of every import in ``tree`` (relative ones resolved)."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([node.module] if node.module else []))
            yield node.lineno, base
            for alias in node.names:
                yield node.lineno, f"{base}.{alias.name}"


def module_name(path: Path) -> str:
    return ".".join(path.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")


def within(name: str, module: str) -> bool:
    """Whether the imported ``name`` is ``module`` or something inside it."""
    return name == module or name.startswith(module + ".")


def violations(path: Path, source: str) -> list[str]:
    """Every import of ``source`` (the file ``path``) that a rule forbids, as a message."""
    relative = path.relative_to(REPO).as_posix()
    tree = ast.parse(source)
    found = []
    for part, forbidden, why in RULES:
        if relative != part and not relative.startswith(part + "/"):
            continue
        for line, name in imported(tree, module_name(path), path.name == "__init__.py"):
            for prefix in forbidden:
                if name == prefix.rstrip(".") or name.startswith(prefix.rstrip(".") + "."):
                    found.append(f"{relative}:{line} imports {name}: {why}")
    if relative.startswith("datamodules/") and not relative.startswith(WORLD + "/"):
        allowed = [module for file, module in WORLD_EDGES if file == relative]
        for line, name in imported(tree, module_name(path), path.name == "__init__.py"):
            if within(name, "datamodules.synthetic") and not any(within(name, m) for m in allowed):
                found.append(
                    f"{relative}:{line} imports {name}: the reader side never imports the "
                    "synthetic world (docs/architecture.md names the one edge)"
                )
    if relative not in CLI_USERS:
        for line, name in imported(tree, module_name(path), path.name == "__init__.py"):
            if name == "ma2t_pl.cli" or name.startswith("ma2t_pl.cli."):
                found.append(f"{relative}:{line} imports {name}: only `python -m ma2t_pl` runs it")
    return sorted(set(found))


def project_files() -> list[Path]:
    return sorted(p for package in PACKAGES for p in (REPO / package).rglob("*.py"))


def test_no_part_imports_what_it_must_not():
    problems = [v for path in project_files() for v in violations(path, path.read_text())]
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize(
    ("path", "source", "expected"),
    [
        ("ma2t_pl/models/new.py", "def f():\n    import lightning.pytorch as pl\n", "lightning"),
        ("ma2t_pl/models/new.py", "from ma2t_pl.adversary import pgd_attack\n", "adversary"),
        ("ma2t_pl/adversary/new.py", "from ma2t_pl.models.uniad_mini import UniADMini\n", "model"),
        ("ma2t_pl/adversary/new.py", "from ..models import UniADMini\n", "model"),
        ("ma2t_pl/metrics/new.py", "from lightning.pytorch import LightningModule\n", "Lightning"),
        ("datamodules/new.py", "from ma2t_pl.models.bev import BEVEncoder\n", "no model"),
        ("ma2t_pl/evaluation/new.py", "from ma2t_pl.cli import main\n", "python -m ma2t_pl"),
        ("datamodules/targets.py", "from datamodules.synthetic import world\n", "synthetic world"),
        (
            "datamodules/samples.py",
            "def f():\n    from datamodules.synthetic.generate import generate_dataroot\n",
            "synthetic world",
        ),
    ],
)
def test_a_forbidden_import_is_reported(path: str, source: str, expected: str):
    found = violations(REPO / path, source)
    assert found and expected in found[0], found


def test_the_world_imports_the_reader_and_the_datamodule_its_generator_only():
    world = "from datamodules.nuscenes_reader import DatasetFormatError\n"
    assert violations(REPO / "datamodules/synthetic/new.py", world) == []
    generator = "def f():\n    from datamodules.synthetic.generate import generate_dataroot\n"
    assert violations(REPO / "datamodules/datamodule.py", generator) == []
    renderer = "from datamodules.synthetic.render import Renderer\n"
    assert violations(REPO / "datamodules/datamodule.py", renderer)


def runtime_imports(tree: ast.AST) -> ast.AST:
    """``tree`` without its ``if TYPE_CHECKING:`` blocks (imports for annotations only)."""

    class Strip(ast.NodeTransformer):
        def visit_If(self, node: ast.If) -> ast.AST | None:
            test = node.test
            name = test.id if isinstance(test, ast.Name) else getattr(test, "attr", None)
            if name == "TYPE_CHECKING":
                return ast.copy_location(
                    ast.If(test=node.test, body=[ast.Pass()], orelse=node.orelse), node
                )
            return self.generic_visit(node)

    return Strip().visit(tree)


def import_graph(sources: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    """Module -> the project modules it imports at run time; ``sources``: module -> (source,
    whether it is a package's ``__init__``)."""

    def own(name: str) -> str | None:
        while name and name not in sources:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for module, (source, is_package) in sources.items():
        tree = runtime_imports(ast.parse(source))
        deps = {own(name) for _, name in imported(tree, module, is_package)}
        graph[module] = {d for d in deps if d is not None and d != module}
    return graph


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    try:
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError as err:
        return list(err.args[1])
    return None


def test_the_project_modules_import_each_other_without_a_cycle():
    sources = {module_name(p): (p.read_text(), p.name == "__init__.py") for p in project_files()}
    found = cycle(import_graph(sources))
    assert found is None, f"import cycle: {' -> '.join(found)}"


def test_a_cycle_hidden_in_a_function_is_found_and_a_type_only_import_is_not():
    hidden = {
        "pkg.cli": ("from pkg.jobs import run\n", False),
        "pkg.jobs": ("def run():\n    from pkg.cli import main\n", False),
    }
    assert set(cycle(import_graph(hidden))) == {"pkg.cli", "pkg.jobs"}
    typed = {
        "pkg.cli": ("from pkg.jobs import run\n", False),
        "pkg.jobs": (
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pkg.cli\n",
            False,
        ),
    }
    assert cycle(import_graph(typed)) is None
