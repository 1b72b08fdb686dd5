"""The test suite's own layout: the rigs the node tests share live in tests/rigs.py, and no test
module imports another (a test module is for pytest to collect, not a library: shared code lives
in the helper modules, so that running one test file never runs or depends on another's setup)."""

from __future__ import annotations

import ast
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def imports_of_test_modules(folder: Path) -> list[str]:
    """`file:line: module` for every import of a test_* module by a module in `folder`."""
    out = []
    for path in sorted(folder.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            out += [f"{path.name}:{node.lineno}: {n}" for n in names if n.split(".")[0].startswith("test_")]
    return out


def rig_classes(folder: Path) -> list[str]:
    """`file:line: class` for every class named *Rig defined in `folder` outside rigs.py."""
    return [f"{path.name}:{node.lineno}: {node.name}"
            for path in sorted(folder.glob("*.py")) if path.name != "rigs.py"
            for node in ast.walk(ast.parse(path.read_text(), str(path)))
            if isinstance(node, ast.ClassDef) and node.name.endswith("Rig")]




def test_no_test_module_imports_another():
    assert imports_of_test_modules(TESTS) == []


def test_the_shared_rigs_are_in_rigs_py_only():
    assert rig_classes(TESTS) == []
    import rigs
    assert {"ControllerRig", "DriverRig", "LockstepRobot", "VcanRig", "RemoteRig"} <= set(rigs.__all__)


def test_the_checks_find_what_they_look_for(tmp_path):
    (tmp_path / "test_a.py").write_text("import os\nfrom test_b import helper\n")
    (tmp_path / "test_b.py").write_text("import test_a as a\nfrom . import test_c\nclass LocalRig:\n    pass\n")
    (tmp_path / "rigs.py").write_text("class SharedRig:\n    pass\n")
    assert imports_of_test_modules(tmp_path) == ["test_a.py:2: test_b", "test_b.py:1: test_a"]
    assert rig_classes(tmp_path) == ["test_b.py:3: LocalRig"]
