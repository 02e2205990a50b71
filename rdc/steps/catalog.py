"""The steps' records without importing their modules: `STEP = Step(...)` read from each module's source.

A step module imports its heavy libraries at the top (pycolmap, open3d, cv2, scipy, sklearn: 4 s of
imports); `rdc steps`, `rdc status`, `rdc run --help` and the check of `--only STEP` need the records
alone. Each keyword of the `Step(...)` call is a literal, except `run` (here a stand-in that imports
the module when called) and the functions of `partial_reads` (imported from where the module
imports them, when called). A record written otherwise is read by importing its module, so that
the answer is the same either way (tests/test_cli_fast.py compares the two).
"""

from __future__ import annotations

import ast
import difflib
import importlib
import importlib.util
from functools import lru_cache
from pathlib import Path

from rdc.errors import UserError
from rdc.step import Step
from rdc.steps import MODULES

_LITERAL_FIELDS = ("name", "doc", "config_keys", "inputs", "reads", "writes", "config_files", "optional_reads")


class _Deferred:
    """`module.attribute`, imported on the first call."""

    def __init__(self, module: str, attribute: str):
        self.module, self.attribute = module, attribute

    def resolve(self):
        return getattr(importlib.import_module(self.module), self.attribute)

    def __call__(self, *args, **kwargs):
        return self.resolve()(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<deferred {self.module}.{self.attribute}>"


class _DeferredRun(_Deferred):
    """A step's run: the module's own STEP.run."""

    def resolve(self):
        return importlib.import_module(self.module).STEP.run


def _step_call(tree: ast.Module) -> ast.Call | None:
    for node in tree.body:
        if isinstance(node, ast.Assign) and [getattr(t, "id", None) for t in node.targets] == ["STEP"] \
                and isinstance(node.value, ast.Call) and getattr(node.value.func, "id", None) == "Step":
            return node.value
    return None


def _imported_from(tree: ast.Module, name: str) -> str | None:
    """The module a top-level `from X import name` takes `name` from."""
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 0:
            if any((alias.asname or alias.name) == name and alias.name == name for alias in node.names):
                return node.module
    return None


def _defining_module(module: str, name: str) -> str:
    """The module that defines `name`, following `from X import name` re-exports (rdc's own modules
    only): the digest of a partial read is then imported without its re-exporter's libraries."""
    for _ in range(5):
        spec = importlib.util.find_spec(module) if module.startswith("rdc.") else None
        if spec is None or not spec.origin or not spec.origin.endswith(".py"):
            return module
        source = _imported_from(ast.parse(Path(spec.origin).read_text()), name)
        if source is None:
            return module
        module = source
    return module


def _partial_reads(value: ast.expr, tree: ast.Module) -> tuple:
    reads = []
    for element in value.elts:
        artifact, function = element.elts
        source = _imported_from(tree, function.id)
        if source is None:
            raise ValueError(f"{function.id} is not imported by name")
        reads.append((ast.literal_eval(artifact), _Deferred(_defining_module(source, function.id), function.id)))
    return tuple(reads)


def _record(module: str) -> Step:
    path = Path(__file__).with_name(f"{module}.py")
    tree = ast.parse(path.read_text(), str(path))
    call = _step_call(tree)
    qualified = f"rdc.steps.{module}"
    try:
        if call is None or call.args:
            raise ValueError("no STEP = Step(keyword=...)")
        fields = {}
        for keyword in call.keywords:
            if keyword.arg in _LITERAL_FIELDS:
                fields[keyword.arg] = ast.literal_eval(keyword.value)
            elif keyword.arg == "partial_reads":
                fields["partial_reads"] = _partial_reads(keyword.value, tree)
            elif keyword.arg != "run":
                raise ValueError(f"keyword {keyword.arg}")
        return Step(run=_DeferredRun(qualified, "run"), **fields)
    except (ValueError, TypeError, AttributeError):  # not written as literals: the module itself says
        return importlib.import_module(qualified).STEP


@lru_cache(maxsize=1)
def _records() -> tuple[Step, ...]:
    return tuple(_record(module) for module in MODULES)


def light_steps() -> list[Step]:
    """Every step's record, in pipeline order, without importing the step modules."""
    return list(_records())


def step_names() -> list[str]:
    return [step.name for step in _records()]


def check_step_name(name: str | None, option: str) -> None:
    """A UserError naming the closest step when `name` (given with `option`) is not a step."""
    if name is None or name in step_names():
        return
    close = difflib.get_close_matches(name, step_names(), n=1)
    hint = f"did you mean {close[0]}? " if close else ""
    raise UserError(f"{option} {name}: no such step; {hint}`rdc steps` lists them")
