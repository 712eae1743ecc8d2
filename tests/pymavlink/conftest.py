"""Fixtures for the pymavlink cross-checks of the radiovis MAVLink layer.

Run from the repository root after building the Rust example:
    cargo build --release --examples
    scripts/setup-venv.sh
    .venv/bin/python -m pytest tests/pymavlink
The Rust binaries are looked up in $RADIOVIS_BIN_DIR, else $CARGO_TARGET_DIR/release, else
target/release.
"""
import importlib.util
import os
import sys
from pathlib import Path

# pymavlink picks MAVLink 1 or 2 when it is first imported: set this before anything imports it.
os.environ["MAVLINK20"] = "1"

import pytest  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
sys.path.insert(0, str(HERE))

import gen_dialect  # noqa: E402


def _import_file(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def generated() -> dict:
    """Paths of the mavgen outputs in target/pymavlink (generation fails on an id collision
    with ardupilotmega or with pymavlink's `all` dialect)."""
    return gen_dialect.generate()


@pytest.fixture(scope="session")
def rv(generated):
    """The generated ardupilotmega + radiovis module (pymavlink API: MAVLink, *_encode, ...)."""
    return _import_file("radiovis_apm", generated["radiovis_apm"])


@pytest.fixture(scope="session")
def rv_all(generated):
    """The generated all + radiovis module."""
    return _import_file("radiovis_all", generated["radiovis_all"])


@pytest.fixture(scope="session")
def bin_dir() -> Path:
    """Directory of the release build (binaries; examples are in examples/)."""
    if os.environ.get("RADIOVIS_BIN_DIR"):
        return Path(os.environ["RADIOVIS_BIN_DIR"])
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    if not target.is_absolute():
        target = REPO / target
    return target / "release"


@pytest.fixture(scope="session")
def xcheck(bin_dir) -> Path:
    """The Rust side of the cross-check (examples/wire_xcheck.rs)."""
    exe = bin_dir / "examples" / ("wire_xcheck.exe" if os.name == "nt" else "wire_xcheck")
    if not exe.exists():
        pytest.fail(f"{exe} not found: run `cargo build --release --examples` first")
    return exe


@pytest.fixture
def sitl_rig(tmp_path, bin_dir, rv):
    """A factory of `harness.Rig`s (the real `radiovis` beside the real `radiovis-sim sitl`,
    configured in tmp_path): `rig = sitl_rig(autopilot="px4", speedup=2, auto_start=True)`.
    Teardown stops every process (SIGTERM, then SIGKILL) and closes every socket, even when
    the test failed; it prints the logs' tails (shown by pytest for failed tests) and fails
    if either binary panicked or the SITL rejected anything the service sent it."""
    from harness import Rig

    rigs = []

    def start(**options):
        rig = Rig(rv, bin_dir, tmp_path / f"rig{len(rigs)}", **options)
        rigs.append(rig)
        return rig.start()

    yield start
    problems = [p for rig in rigs for p in rig.close_and_check()]
    assert not problems, "\n".join(problems)
