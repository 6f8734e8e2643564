"""Public functions and methods carry full type annotations (issue 17: ``py.typed`` is shipped).

Walks every module of the installed packages, and for each public function and each public method of
a public class *defined in that module* requires an annotation on every named parameter (``self``/``cls``
excepted, ``*args``/``**kwargs`` included) and on the return (``__init__`` may omit it). Annotations are
read from ``inspect.signature(..., eval_str=False)``, so string annotations (``from __future__ import
annotations``) are never evaluated.
"""
from __future__ import annotations

import importlib
import inspect
import pkgutil
from collections.abc import Iterator

import ignota
import ignota.experiments
import ignota.inference
import ignota.models
import ignota.policies

PACKAGES = (ignota, ignota.models, ignota.inference, ignota.policies, ignota.experiments)

# Public functions not yet annotated, as "module:qualname". This set should only ever shrink: annotate a
# function and delete its line here. A new public function must be annotated (the test fails otherwise),
# and a line here that is annotated now fails too, so the list cannot go stale. It started at 217 entries
# (16:52 UTC, issue 17) and is empty now: keep it so. Add to it only with a reason in the commit message.
ALLOWLIST: set[str] = set()


def _modules() -> Iterator[str]:
    seen: set[str] = set()
    for package in PACKAGES:
        names = [package.__name__]
        names += [info.name for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".")]
        for name in names:
            if name not in seen and not name.endswith(".__main__"):
                seen.add(name)
                yield name


def _callables(module: object, module_name: str) -> Iterator[tuple[str, object]]:
    for name, obj in vars(module).items():
        if name.startswith("_"):
            continue
        if inspect.isfunction(obj) and obj.__module__ == module_name:
            yield name, obj
        elif inspect.isclass(obj) and obj.__module__ == module_name:
            fields = getattr(obj, "__dataclass_fields__", {})
            for attr, member in vars(obj).items():
                if (attr.startswith("_") and attr != "__init__") or attr in fields:
                    continue  # a dataclass field whose default is a function is data, not a method
                if isinstance(member, (staticmethod, classmethod)):
                    member = member.__func__
                elif isinstance(member, property):
                    member = member.fget
                if inspect.isfunction(member) and member.__module__ == module_name:
                    # dataclass-generated __init__ is fully annotated from the fields; skip generated code
                    if attr == "__init__" and member.__qualname__ != f"{obj.__qualname__}.__init__":
                        continue
                    yield f"{name}.{attr}", member


def _missing(function: object, qualname: str) -> list[str]:
    signature = inspect.signature(function, eval_str=False)
    missing = []
    for index, (name, parameter) in enumerate(signature.parameters.items()):
        if index == 0 and "." in qualname and name in ("self", "cls"):
            continue
        if parameter.annotation is inspect.Parameter.empty:
            missing.append(name)
    if signature.return_annotation is inspect.Signature.empty and not qualname.endswith(".__init__"):
        missing.append("return")
    return missing


def unannotated() -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for module_name in _modules():
        module = importlib.import_module(module_name)
        for qualname, function in _callables(module, module_name):
            missing = _missing(function, qualname)
            if missing:
                found[f"{module_name}:{qualname}"] = missing
    return found


def test_public_functions_are_annotated() -> None:
    found = unannotated()
    new = sorted(key for key in found if key not in ALLOWLIST)
    assert not new, "public functions without full annotations (missing parameters / return):\n" + "\n".join(
        f"  {key}: {', '.join(found[key])}" for key in new
    )


def test_allowlist_only_shrinks() -> None:
    found = unannotated()
    stale = sorted(key for key in ALLOWLIST if key not in found)
    assert not stale, "annotated (or removed) now, delete from ALLOWLIST:\n" + "\n".join(f"  {k}" for k in stale)


def test_the_check_catches_a_missing_annotation() -> None:
    def public(x, y: int):  # noqa: ANN001, ANN202
        return x

    def typed(x: int, *args: int, **kwargs: str) -> int:
        return x

    assert _missing(public, "public") == ["x", "return"]
    assert _missing(typed, "typed") == []
