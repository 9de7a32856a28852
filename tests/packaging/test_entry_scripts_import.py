"""`make demo` and `make bench` run code no other test imports: each of their modules must
import against the current package (a renamed function breaks them at the first line)."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCHES = sorted(p.stem for p in (REPO / "bench").glob("bench_*.py"))


@pytest.mark.parametrize("name", BENCHES)
def test_benchmark_module_imports_and_has_main(name):
    module = importlib.import_module(f"bench.{name}")
    assert callable(module.main)


def test_demo_script_imports_and_has_main():
    spec = importlib.util.spec_from_file_location("_vitamin_demo", REPO / "scripts" / "demo.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)  # its main() runs only under __main__
    finally:
        del sys.modules[spec.name]
    assert callable(module.main)
