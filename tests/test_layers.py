"""The import layering of .importlinter holds, and a bad import breaks the contract that names it.

Each case runs the venv's ``lint-imports`` (about 0.3 s) from the repository root, with ``--no-cache``
so that neither a stale graph nor a left-behind cache directory plays a part.
"""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"

LAYERS = "shared layers: transport > estimators > integrity > map | gnss > protocol > intervals"
LIBRARY = "nothing under shared imports sim_feeder, services or deploy"
TRANSPORT = "only services, sim_feeder and deploy import shared.transport"
ZENOH = "only shared.transport imports zenoh"
SERVICES = "services do not import each other"


def lint_imports() -> tuple[int, str]:
    assert LINT_IMPORTS.exists(), f"{LINT_IMPORTS} is missing: pip install -e '.[test]'"
    # a wide console, so that rich does not wrap a contract's name over two lines
    env = {**os.environ, "COLUMNS": "400", "NO_COLOR": "1"}
    proc = subprocess.run(
        [str(LINT_IMPORTS), "--no-cache"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    # collapse whitespace as well, in case a name is wrapped all the same
    return proc.returncode, re.sub(r"\s+", " ", proc.stdout + proc.stderr)


def test_project_keeps_every_contract():
    code, out = lint_imports()
    assert code == 0, out
    for name in (LAYERS, LIBRARY, TRANSPORT, ZENOH, SERVICES):
        assert f"{name} KEPT" in out, out


@pytest.mark.parametrize(
    ("probe", "source", "broken"),
    [
        ("shared/intervals/_bad_import_probe.py", "import shared.transport.bus\n", [LAYERS, TRANSPORT]),
        ("shared/map/_bad_import_probe.py", "import shared.gnss.geodesy\n", [LAYERS]),
        ("shared/protocol/_bad_import_probe.py", "from sim_feeder import scenario\n", [LIBRARY]),
        ("shared/estimators/_bad_import_probe.py", "import zenoh\n", [ZENOH]),
        ("services/cpf/_bad_import_probe.py", "import services.horizon.service\n", [SERVICES]),
    ],
    ids=["intervals-imports-transport", "map-imports-gnss", "shared-imports-simulator", "zenoh", "services"],
)
def test_bad_import_breaks_its_contract(probe, source, broken):
    path = ROOT / probe
    assert not path.exists(), f"{path} exists already: not overwriting it"
    try:
        path.write_text(source)
        code, out = lint_imports()
    finally:
        path.unlink(missing_ok=True)
    assert code != 0, out
    for name in broken:
        assert f"{name} BROKEN" in out, out
