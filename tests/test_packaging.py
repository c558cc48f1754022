"""One installed package: the root folders model/, export/, server/ and client/ are yolo3d's
sub-packages and are imported only as such. From the repository's root they are importable by
their bare names too (the root is on sys.path there), and `import model.config` beside
`import yolo3d.model.config` would load the same file twice, as two modules with two distinct
Config classes. (The wheel's contents: tests/test_dockerfile.py.)"""
from __future__ import annotations

import re
import subprocess

from tests.conftest import REPO, package_folders

BARE = re.compile(r"^\s*(?:from|import)\s+(model|export|server|client)\b", re.MULTILINE)


def test_no_source_imports_a_sub_package_by_its_bare_name():
    files = subprocess.run(["git", "ls-files", "*.py", "*.sh", "*.md"], cwd=REPO,
                           capture_output=True, text=True, check=True).stdout.split()
    assert len(files) > 50
    bare = [f"{f}: {m.group(0).strip()}" for f in files
            for m in BARE.finditer((REPO / f).read_text())]
    assert not bare, bare


def test_the_version_is_written_once_and_read_from_the_installed_metadata():
    import tomllib

    import yolo3d
    from yolo3d.cli import main  # noqa: F401  (the CLI's --version reads yolo3d.__version__)

    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert yolo3d.__version__ == version
    sources = [REPO / "yolo3d" / "__init__.py", REPO / "export" / "bundle.py"]
    assert not any(f'"{version}"' in f.read_text() for f in sources)


def test_every_source_folder_is_an_installed_package():
    """A folder of modules left out of pyproject.toml's list would be missing from the wheel
    (and the Docker image) while the editable install still finds it."""
    folders = set(package_folders().values())
    on_disk = {init.parent.relative_to(REPO).as_posix()
               for root in ("yolo3d", "model", "export", "server", "client")
               for init in (REPO / root).rglob("__init__.py")}
    assert len(on_disk) >= 8
    assert on_disk == folders, (sorted(on_disk - folders), sorted(folders - on_disk))
