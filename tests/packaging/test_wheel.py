"""The wheel ships only the product (shared/, device/, server/), and the product imports
only what its extras install: no test/demo builder (synth/) and no dev dependency."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
import zipfile
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PRODUCT = ("shared", "device", "server")
# what each package may import, beyond the standard library and the packages it builds on
EXTRAS = {
    "shared": (),
    "device": ("device",),
    "server": ("server", "slam", "export", "train", "scale"),
}
# shared/ is installed with the device or the server extra, never alone: it may use what both
# of them install (shared.sync_markers draws and finds the markers with OpenCV)
BOTH_SIDES = ("device", "server")
BUILDS_ON = {"shared": {"shared"}, "device": {"device", "shared"}, "server": {"server", "shared"}}
# installed by the Pi's apt (python3-picamera2, python3-lgpio), never by pip: docs/hardware.md
SYSTEM_MODULES = {"picamera2", "libcamera", "lgpio"}


def _requirement_names(specs: list[str]) -> set[str]:
    return {re.split(r"[\s<>=!~;\[]", spec, maxsplit=1)[0].lower().replace("_", "-")
            for spec in specs}  # fmt: skip


def _allowed_distributions(package: str) -> set[str]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    names = _requirement_names(project["dependencies"])
    for extra in EXTRAS[package]:
        names |= _requirement_names(extras[extra])
    if package == "shared":
        names |= set.intersection(*(_requirement_names(extras[e]) for e in BOTH_SIDES))
    return names


def _imports(path: Path) -> set[str]:
    """Top-level names of every absolute import in the file, lazy ones included."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found


@pytest.mark.parametrize("package", PRODUCT)
def test_product_imports_only_its_own_dependencies(package):
    allowed = _allowed_distributions(package)
    dists = packages_distributions()
    wrong = []
    for path in sorted((REPO / package).rglob("*.py")):
        for name in sorted(_imports(path)):
            if name in sys.stdlib_module_names or name == "__future__" or name in SYSTEM_MODULES:
                continue
            if name in BUILDS_ON[package]:
                continue
            owners = {d.lower().replace("_", "-") for d in dists.get(name, [name])}
            if not owners & allowed:
                wrong.append(f"{path.relative_to(REPO)} imports {name} ({', '.join(owners)})")
    assert not wrong, "imports outside the extras of " + package + ":\n" + "\n".join(wrong)


def test_wheel_holds_only_the_product(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
         "--wheel-dir", str(tmp_path), str(REPO)],
        check=True,
    )  # fmt: skip
    (wheel,) = tmp_path.glob("vitamin-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {*PRODUCT, "vitamin-0.1.0.dist-info"}, sorted(tops)
    assert not [n for n in names if "/tests/" in n or n.endswith((".pyc", ".part"))]
    # the web pages' templates and static files travel with the server
    assert "server/web/templates/session.html" in names
    assert "server/web/static/vendor/tus.min.js" in names
