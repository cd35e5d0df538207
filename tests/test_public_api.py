"""Each package's public names (``__all__``) resolve, and importing a package stays light."""

import importlib
import subprocess
import sys

import pytest


@pytest.mark.parametrize("package", ["scenarios", "dgsm", "simloop"])
def test_every_public_name_resolves(package):
    module = importlib.import_module(package)
    assert module.__all__ == sorted(module.__all__)
    for name in module.__all__:
        assert getattr(module, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nosuch'"):
        module.nosuch  # noqa: B018


@pytest.mark.parametrize("package", ["scenarios", "dgsm", "simloop"])
def test_importing_a_package_loads_neither_torch_nor_a_simulator(package):
    heavy = "{'torch', 'libsumo', 'highway_env'}"
    code = f"import sys, {package}; print(sorted({heavy} & set(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
