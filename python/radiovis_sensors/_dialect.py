"""The radiovis MAVLink dialect for pymavlink, generated from radiovis.xml on first use.

No generated code is shipped or committed. The first call to `dialect()` runs pymavlink's own
mavgen over pymavlink's shipped ardupilotmega.xml (with its includes, common.xml among them)
and radiovis.xml into one Python module, exactly as tests/pymavlink/gen_dialect.py does for
the test suite (`radiovis_apm.py`), and imports it. The module is kept in a per-user cache:

    $RADIOVIS_SENSORS_CACHE, else $XDG_CACHE_HOME/radiovis_sensors, else ~/.cache/radiovis_sensors
      <sha256 of radiovis.xml, 16 hex>-pymavlink-<pymavlink version>/radiovis_apm.py

so a changed XML, or another pymavlink, gets its own module; the same XML is generated once.
Generation writes into a temporary directory and moves the finished module into place
(os.replace), so concurrent first uses and interrupted runs never leave a partial module.

Where radiovis.xml comes from (the first that exists):
  1. $RADIOVIS_SENSORS_XML, if set (it must exist);
  2. radiovis_sensors/radiovis.xml inside the installed package: the build (python/setup.py)
     copies src/mavlink/radiovis.xml there, into wheels and sdists only;
  3. ../../src/mavlink/radiovis.xml next to this package in a source checkout (the package
     imported from python/ on sys.path, or an editable install).
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from types import ModuleType
from typing import Optional

MODULE_NAME = "radiovis_apm"
XML_ENV = "RADIOVIS_SENSORS_XML"
CACHE_ENV = "RADIOVIS_SENSORS_CACHE"
_HERE = Path(__file__).resolve().parent
_PACKAGE_XML = _HERE / "radiovis.xml"
_SOURCE_XML = _HERE.parent.parent / "src" / "mavlink" / "radiovis.xml"

_lock = threading.Lock()
_loaded: Optional[ModuleType] = None
_loaded_path: Optional[Path] = None


class DialectError(RuntimeError):
    """radiovis.xml not found, pymavlink missing, or mavgen failed."""


def xml_path() -> Path:
    """The radiovis.xml the dialect is (or will be) generated from."""
    override = os.environ.get(XML_ENV)
    if override:
        path = Path(override).expanduser()
        if not path.is_file():
            raise DialectError(f"{XML_ENV}={override}: no such file")
        return path.resolve()
    for path in (_PACKAGE_XML, _SOURCE_XML):
        if path.is_file():
            return path
    raise DialectError(
        f"radiovis.xml not found: neither {_PACKAGE_XML} (installed package data) nor "
        f"{_SOURCE_XML} (source checkout); set {XML_ENV} to the service's "
        "src/mavlink/radiovis.xml")


def cache_root() -> Path:
    """The directory holding the generated modules (not created here)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "radiovis_sensors"


def _pymavlink_dir() -> Path:
    # Found without importing pymavlink: importing it picks MAVLink 1 or 2 from MAVLINK20.
    spec = importlib.util.find_spec("pymavlink")
    if spec is None or spec.origin is None:
        raise DialectError("pymavlink is not installed (pip install pymavlink)")
    return Path(spec.origin).parent


def _pymavlink_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("pymavlink")
    except metadata.PackageNotFoundError:
        # A pymavlink on sys.path without metadata: key on its ardupilotmega.xml instead.
        xml = _pymavlink_dir() / "dialects" / "v20" / "ardupilotmega.xml"
        return "unknown-" + hashlib.sha256(xml.read_bytes()).hexdigest()[:12]


def cache_key(xml_bytes: bytes, pymavlink_version: str) -> str:
    """The cache directory name of a dialect: the XML's hash and the generator's version."""
    return f"{hashlib.sha256(xml_bytes).hexdigest()[:16]}-pymavlink-{pymavlink_version}"


def dialect_path() -> Path:
    """Where the generated module for the current XML and pymavlink is (it may not exist)."""
    return cache_root() / cache_key(xml_path().read_bytes(), _pymavlink_version()) / \
        f"{MODULE_NAME}.py"


def _mavgen(output: Path, xmls: list) -> None:
    cmd = [sys.executable, "-m", "pymavlink.tools.mavgen", "--lang=Python3",
           "--wire-protocol=2.0", f"--output={output}", *map(str, xmls)]
    r = subprocess.run(cmd, env=dict(os.environ, MAVLINK20="1"), capture_output=True,
                       text=True)
    if r.returncode != 0 or not output.is_file():
        lines = (r.stdout + r.stderr).splitlines()
        errors = [line for line in lines if "ERROR" in line] or lines[-20:]
        raise DialectError(f"mavgen failed (exit {r.returncode}): {' '.join(cmd)}\n"
                           + "\n".join(errors))


def generate(force: bool = False) -> Path:
    """Generate the module into the cache unless it is there already; returns its path."""
    xml = xml_path()
    target = dialect_path()
    if target.is_file() and not force:
        return target
    apm = _pymavlink_dir() / "dialects" / "v20" / "ardupilotmega.xml"
    if not apm.is_file():
        raise DialectError(f"pymavlink ships no {apm}")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DialectError(f"cannot create the dialect cache {target.parent} ({e}); set "
                           f"{CACHE_ENV} to a writable directory") from e
    work = Path(tempfile.mkdtemp(prefix=".generating-", dir=target.parent.parent))
    try:
        # mavgen names the dialect after the output file: generate under the final name.
        out = work / target.name
        _mavgen(out, [apm, xml])
        os.replace(out, target)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return target


def _import(path: Path) -> ModuleType:
    name = f"radiovis_sensors._generated.{MODULE_NAME}"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise DialectError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    sys.modules[name] = module
    return module


def dialect() -> ModuleType:
    """The generated ardupilotmega + radiovis pymavlink module (MAVLink, *_encode, enums),
    generating it on the first call of a process whose cache does not have it yet."""
    global _loaded, _loaded_path
    with _lock:
        if _loaded is not None:
            return _loaded
        path = generate()
        try:
            module = _import(path)
        except Exception:
            # A module left by another pymavlink build or damaged on disk: generate afresh.
            path = generate(force=True)
            module = _import(path)
        if getattr(module, "MAVLINK_MSG_ID_RADIOVIS_DETECTION", None) != 61501:
            raise DialectError(f"{path} does not define the radiovis messages")
        _loaded, _loaded_path = module, path
        return module


def loaded_path() -> Optional[Path]:
    """The file the loaded dialect came from (None before `dialect()`)."""
    return _loaded_path
