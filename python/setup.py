"""Build hook: ship the repository's src/mavlink/radiovis.xml inside the package.

The XML has one home, src/mavlink/radiovis.xml (the Rust build generates the service's
bindings from it). It is not copied into python/: building a wheel copies it into the built
package (build/lib/radiovis_sensors/radiovis.xml), and building an sdist copies it into the
sdist's radiovis_sensors/, where a wheel built from that sdist then finds it. Everything else
is in pyproject.toml.
"""
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
SDIST_XML = HERE / "radiovis_sensors" / "radiovis.xml"  # only in an unpacked sdist
REPO_XML = HERE.parent / "src" / "mavlink" / "radiovis.xml"  # a repository checkout


def radiovis_xml() -> Path:
    for path in (SDIST_XML, REPO_XML):
        if path.is_file():
            return path
    raise SystemExit(f"radiovis.xml not found: build from the radiovis repository "
                     f"({REPO_XML}) or from its sdist ({SDIST_XML})")


class BuildPy(build_py):
    def run(self):
        super().run()
        dest = Path(self.build_lib) / "radiovis_sensors" / "radiovis.xml"
        dest.parent.mkdir(parents=True, exist_ok=True)
        self.copy_file(str(radiovis_xml()), str(dest), preserve_mode=False)


class Sdist(sdist):
    def make_release_tree(self, base_dir, files):
        super().make_release_tree(base_dir, files)
        dest = Path(base_dir) / "radiovis_sensors" / "radiovis.xml"
        if dest.exists():
            dest.unlink()  # a hard link to the source, if the file list had it
        self.copy_file(str(radiovis_xml()), str(dest), preserve_mode=False)


setup(cmdclass={"build_py": BuildPy, "sdist": Sdist})
