"""The install is what the README and CI say: ranges in pyproject.toml, the tested pins in
constraints.txt inside those ranges, and console scripts that resolve to the entry points."""

import importlib
import pathlib
import tomllib

from packaging.requirements import Requirement

ROOT = pathlib.Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[name.lower().replace("_", "-")] = version
    return pins


def test_every_runtime_dependency_is_a_range_with_a_tested_pin_inside_it():
    pins = _pins()
    for spec in PROJECT["dependencies"]:
        req = Requirement(spec)
        name = req.name.lower().replace("_", "-")
        assert not any(s.operator == "==" for s in req.specifier), f"{spec}: give a range, pin in constraints.txt"
        assert name in pins, f"{name} has no pin in constraints.txt"
        assert req.specifier.contains(pins[name]), f"constraints.txt pins {name}=={pins[name]}, outside {spec}"


def test_console_scripts_resolve_to_callables():
    for script, target in PROJECT["scripts"].items():
        module, _, attr = target.partition(":")
        assert callable(getattr(importlib.import_module(module), attr)), script


def test_readme_and_ci_install_with_the_constraints():
    readme_install = (ROOT / "README.md").read_text().split("```bash\n", 1)[1].splitlines()[0]
    assert "-c constraints.txt" in readme_install
    assert "-c constraints.txt" in (ROOT / ".ci" / "run").read_text()
