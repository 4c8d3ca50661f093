"""Layering: ``driverstyle/learn/`` never imports a simulator or what drives one.

Static: every module under ``driverstyle/learn/`` is parsed with :mod:`ast` (no import runs), and
each ``import`` / ``from … import`` (module level or inside a function, relative ones resolved)
is checked against the packages learn/ must not reach.
"""

from __future__ import annotations

import ast
from pathlib import Path

import driverstyle

LEARN = Path(driverstyle.__file__).parent / "learn"

#: What learn/ must not import: the simulators, the gymnasium environment over SUMO, the code
#: that runs policies in a simulator, and the SUMO leader replay.
FORBIDDEN = ("driverstyle.sim", "driverstyle.envs", "driverstyle.drive", "driverstyle.replay")

#: (module, imported name) pairs tolerated, each with the reason (none: finetune reads its
#: stretches from the pure driverstyle.segments).
ALLOWED: set[tuple[str, str]] = set()


def module_name(path: Path) -> str:
    """``driverstyle.learn.gail`` of ``…/driverstyle/learn/gail.py`` (a package: its ``__init__``)."""
    return ".".join(["driverstyle", *path.relative_to(LEARN.parent).with_suffix("").parts]).removesuffix(".__init__")


def imported_modules(source: str, module: str, *, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in the source of ``module``; ``from a import b``
    gives both ``a`` and ``a.b`` (``b`` may be a submodule, as in ``from driverstyle import sim``)."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            name = ".".join([*base, *([node.module] if node.module else [])])
            found.append((node.lineno, name))
            found += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
    return found


def forbidden(name: str) -> bool:
    return any(name == f or name.startswith(f + ".") for f in FORBIDDEN)


def test_the_checker_sees_every_form_of_import():
    # The check itself can fail: each of these forms is caught, the harmless ones are not.
    cases = {
        "import driverstyle.sim.sumo": True,
        "from driverstyle.envs import CarFollowingEnv": True,
        "from driverstyle import drive": True,
        "from .. import replay": True,
        "from ..sim.base import run_episode": True,
        "def f():\n    import driverstyle.sim": True,
        "from driverstyle.simulation_notes import x": False,
        "from driverstyle.types import GAP_RANGE": False,
        "from . import model": False,
        "from .sim import x": False,  # driverstyle.learn.sim, not driverstyle.sim
    }
    for source, expected in cases.items():
        assert any(forbidden(m) for _, m in imported_modules(source, "driverstyle.learn.probe")) == expected, source
    assert forbidden(dict(imported_modules("from .. import envs", "driverstyle.learn", is_package=True))[1])


def test_learn_imports_no_simulator():
    modules = sorted(LEARN.rglob("*.py"))
    assert {p.name for p in modules} >= {"gail.py", "ppo.py", "train.py", "model.py", "finetune.py"}
    offences = []
    for path in modules:
        module = module_name(path)
        seen = set()
        for line, name in imported_modules(path.read_text(), module, is_package=path.name == "__init__.py"):
            if forbidden(name) and line not in seen and not any(module == m and (name == a or name.startswith(a + ".")) for m, a in ALLOWED):
                seen.add(line)
                offences.append(f"{path.relative_to(LEARN.parent.parent)}:{line} imports {name}")
    assert not offences, "driverstyle/learn/ must not import " + ", ".join(FORBIDDEN) + ":\n" + "\n".join(offences)
