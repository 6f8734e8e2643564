"""The subpackages' lazy top-level exports (``from ignota.policies import population_annealing``)."""

import importlib
import pkgutil
import subprocess
import sys

import pytest

PACKAGES = ["ignota.inference", "ignota.policies"]


def _submodule_exports(package: str) -> dict[str, str]:
    pkg = importlib.import_module(package)
    out = {}
    names = {info.name for info in pkgutil.iter_modules(pkg.__path__)}
    for info in pkgutil.iter_modules(pkg.__path__):
        module = importlib.import_module(f"{package}.{info.name}")
        for name in getattr(module, "__all__", []):
            if name not in names:  # a submodule's name is bound to the submodule once imported
                out.setdefault(name, info.name)
    return out


@pytest.mark.parametrize("package", PACKAGES)
def test_exports_match_the_submodules_all(package):
    pkg = importlib.import_module(package)
    assert pkg._EXPORTS == _submodule_exports(package)
    assert sorted(pkg.__all__) == sorted(pkg._EXPORTS)
    assert set(pkg._EXPORTS) <= set(dir(pkg))


@pytest.mark.parametrize("package", PACKAGES)
def test_every_export_resolves_to_the_submodule_object(package):
    pkg = importlib.import_module(package)
    for name, module in pkg._EXPORTS.items():
        assert getattr(pkg, name) is getattr(importlib.import_module(f"{package}.{module}"), name)


def test_unknown_name_is_a_clear_attribute_error():
    import ignota.policies

    with pytest.raises(AttributeError, match="has no attribute 'no_such_thing'"):
        ignota.policies.no_such_thing  # noqa: B018


def test_importing_a_package_loads_no_submodule():
    code = ("import sys, ignota.policies, ignota.inference; "
            "print(sorted(m for m in sys.modules if m.startswith(('ignota.policies.', 'ignota.inference.'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
    code = "from ignota.policies import population_annealing, HSVI; print(population_annealing.__module__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "ignota.policies.annealing"
