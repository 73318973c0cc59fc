"""The layering: the simulator never imports the estimators; the experiments and the CLI sit above both."""

import subprocess
import sys

CHECK = """
import importlib, pkgutil, sys
import {package}
for m in pkgutil.iter_modules({package}.__path__, "{package}."):
    if not any(m.name.startswith(p) for p in {skip!r}):
        importlib.import_module(m.name)
print(sorted({{m.split('.')[0] + ('.' + m.split('.')[1] if m.count('.') else '') for m in sys.modules
             if m.split('.')[0] in ('blur_env', 'estimators')}}))
"""


def _imported(package: str, skip: tuple = ()) -> str:
    proc = subprocess.run([sys.executable, "-c", CHECK.format(package=package, skip=skip)], capture_output=True,
                          text=True, timeout=300, check=True)
    return proc.stdout


def test_the_simulator_never_imports_the_estimators():
    assert "estimators" not in _imported("blur_env")


def test_the_estimators_do_not_import_the_experiments_or_the_cli():
    out = _imported("estimators", skip=("estimators.experiments", "estimators.cli"))
    assert "estimators.experiments" not in out and "estimators.cli" not in out
