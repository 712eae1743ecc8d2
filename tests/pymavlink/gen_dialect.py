#!/usr/bin/env python3
"""Generate the pymavlink modules of the radiovis dialect into target/pymavlink/.

  radiovis.py      src/mavlink/radiovis.xml alone (the three radiovis messages)
  radiovis_apm.py  pymavlink's shipped ardupilotmega.xml (+ its includes, common among them)
                   and radiovis.xml in one module: what a Python simulator or GCS script imports
  radiovis_all.py  pymavlink's shipped all.xml and radiovis.xml: generated only to prove that no
                   radiovis id collides with any dialect pymavlink knows

No MAVLink XML is copied into the repository: mavgen merges several XML files into one module
and resolves the <include>s of ardupilotmega.xml / all.xml next to them, inside the installed
pymavlink package. mavgen exits non-zero on a duplicate message id across the files, so each
generation doubles as a collision check. Equivalent command line:

  MAVLINK20=1 python -m pymavlink.tools.mavgen --lang=Python3 --wire-protocol=2.0 \\
      --output=target/pymavlink/radiovis_apm.py \\
      $(python -c 'import pymavlink,os;print(os.path.dirname(pymavlink.__file__))')/dialects/v20/ardupilotmega.xml \\
      src/mavlink/radiovis.xml

Usage: python tests/pymavlink/gen_dialect.py [OUT_DIR]
"""
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
XML = REPO / "src" / "mavlink" / "radiovis.xml"
OUT = REPO / "target" / "pymavlink"


def pymavlink_dir() -> Path:
    """The installed pymavlink package (found without importing it: MAVLINK20 must be set
    before the first import)."""
    spec = importlib.util.find_spec("pymavlink")
    if spec is None or spec.origin is None:
        raise RuntimeError("pymavlink is not installed; run scripts/setup-venv.sh")
    return Path(spec.origin).parent


def pymavlink_xml(name: str) -> Path:
    path = pymavlink_dir() / "dialects" / "v20" / name
    if not path.exists():
        raise RuntimeError(f"pymavlink ships no {path}")
    return path


def mavgen(output: Path, *xmls: Path) -> Path:
    """Run mavgen (Python 3, MAVLink 2) over `xmls` into `output`; raise with mavgen's own
    output on failure (a duplicate id is reported as `ERROR: Duplicate message id ...`)."""
    cmd = [
        sys.executable, "-m", "pymavlink.tools.mavgen", "--lang=Python3",
        "--wire-protocol=2.0", f"--output={output}", *map(str, xmls),
    ]
    r = subprocess.run(cmd, env=dict(os.environ, MAVLINK20="1"), capture_output=True, text=True)
    if r.returncode != 0 or not output.exists():
        lines = (r.stdout + r.stderr).splitlines()
        errors = [line for line in lines if "ERROR" in line] or lines[-20:]
        raise RuntimeError(
            f"mavgen failed (exit {r.returncode}): {' '.join(cmd)}\n" + "\n".join(errors)
        )
    return output


def _fresh(output: Path, inputs) -> bool:
    return output.exists() and all(output.stat().st_mtime >= p.stat().st_mtime for p in inputs)


def generate(out_dir: Path = OUT) -> dict:
    """Generate (unless up to date) and return {module name: path}."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = {
        "radiovis": [XML],
        "radiovis_apm": [pymavlink_xml("ardupilotmega.xml"), XML],
        "radiovis_all": [pymavlink_xml("all.xml"), XML],
    }
    paths = {}
    for name, xmls in jobs.items():
        output = out_dir / f"{name}.py"
        if not _fresh(output, [*xmls, Path(__file__)]):
            if output.exists():
                output.unlink()
            mavgen(output, *xmls)
        paths[name] = output
    return paths


if __name__ == "__main__":
    for name, path in generate(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT).items():
        print(f"{name}: {path}")
