"""The public facade `worldmodel_audit.*` (`wma.*`): exactly these names, each importable, whatever moves inside.

A module move that drops a facade name, points the lazy table at a module that is gone, or adds a subpackage whose
name shadows a facade name (`import worldmodel_audit.x` sets the attribute `x` on the package) fails here.
"""

from __future__ import annotations

import json
import subprocess
import sys

import worldmodel_audit as wma

FACADE_NAMES = (
    "__version__",
    "AuditError", "AuditSetError", "SimulatorUnavailable",
    "AuditSet", "Branch", "ContrastUnit", "REFERENCE_SET", "load_audit_set",
    "BuildConfig", "Builder", "build", "add_observations", "verify",
    "Batch", "WorldModel", "LoadedModel", "load_model", "score_audit_set",
    "Bounds", "AuditResult", "AuditMetrics", "audit", "score", "train_arrays", "assertions", "metrics",
    "search", "SearchConfig", "strategies", "corpus",
    "Planner", "get_planner", "AttackConfig", "attack", "shrink_plan", "mine", "MineConfig",
    "Task", "get_task", "Operator", "get_operator",
)
MODULES = {"assertions", "metrics", "search", "strategies", "corpus"}  # re-exported as namespaces

# In a fresh interpreter: every module of the package imported first (so a shadowing subpackage is in place), then
# each name taken both ways, and compared with what the lazy table says it is.
CHECK = """
import importlib, json, pkgutil, types
import worldmodel_audit as wma
for info in pkgutil.walk_packages(wma.__path__, "worldmodel_audit."):
    importlib.import_module(info.name)
bad = {}
for name in wma.__all__:
    ns = {}
    exec(f"from worldmodel_audit import {name}", ns)
    if name == "__version__":
        continue
    module, attribute = wma._EXPORTS[name]
    want = importlib.import_module(module)
    want = want if attribute is None else getattr(want, attribute)
    if getattr(wma, name) is not want or ns[name] is not want:
        bad[name] = repr(getattr(wma, name))
    elif (attribute is None) != isinstance(want, types.ModuleType):
        bad[name] = "a module re-exported as an attribute, or an attribute as a module"
modules = sorted(n for n in wma.__all__ if isinstance(getattr(wma, n), types.ModuleType))
print(json.dumps({"bad": bad, "modules": modules}))
"""


def test_the_facade_exports_exactly_its_public_names() -> None:
    assert sorted(wma.__all__) == sorted(FACADE_NAMES)
    assert len(wma.__all__) == len(set(wma.__all__))
    assert sorted(dir(wma)) == sorted(FACADE_NAMES)


def test_every_facade_name_is_importable_and_is_what_the_table_names() -> None:
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, check=True).stdout
    found = json.loads(out.strip().splitlines()[-1])
    assert found["bad"] == {}
    assert set(found["modules"]) == MODULES


def test_importing_the_facade_loads_no_heavy_library() -> None:
    code = ("import sys, worldmodel_audit; print(sorted({'torch', 'hypothesis', 'mani_skill', 'matplotlib'} & "
            "set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
