"""The NumPy core, the server and the client must import with torch (and onnx) unavailable."""
from __future__ import annotations

import subprocess
import sys
import textwrap

from tests.conftest import REPO

# Modules that are torch's side of the project (networks, training, export) and may import it.
# Everything else under these packages is checked.
TORCH_SIDE = tuple(f"yolo3d.{m}" for m in (
    "model.networks", "model.checkpoint", "model.predict", "model.train.dataset",
    "model.train.log", "model.train.loop", "model.train.loss", "model.train.sampler", "export"))

BLOCKER = textwrap.dedent(
    """
    import importlib.abc, sys

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("torch", "onnx", "torchvision"):
                raise ImportError(f"{name} is blocked in this test: it must not be imported")
            return None

    sys.meta_path.insert(0, Block())
    """
)


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKER + textwrap.dedent(code)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_blocker_really_blocks():
    r = _run("import torch")
    assert r.returncode != 0 and "blocked in this test" in r.stderr


def test_core_server_client_import_without_torch():
    r = _run(
        f"""
        import importlib, pkgutil
        torch_side = {TORCH_SIDE!r}
        checked = []
        # Each sub-package is walked from its own folder: in an editable install they are the
        # repository's root folders, not folders of yolo3d/.
        for pkg_name in ("yolo3d", "yolo3d.model", "yolo3d.server", "yolo3d.client"):
            pkg = importlib.import_module(pkg_name)
            checked.append(pkg_name)
            for info in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
                if info.name.startswith(torch_side):
                    continue
                importlib.import_module(info.name)
                checked.append(info.name)
        assert "torch" not in sys.modules and "onnx" not in sys.modules
        print(" ".join(checked))
        """
    )
    assert r.returncode == 0, r.stderr
    checked = r.stdout.split()
    for must in ("model.config", "model.kitti", "model.geometry", "model.pictures",
                 "model.eval.evaluation", "model.train.augment", "model.train.targets",
                 "model.train.splits", "model.train.frames", "model.train.gt_database",
                 "server",
                 "server.app", "client", "client.sdk", "cli"):
        assert "yolo3d." + must in checked


def test_cli_help_without_torch():
    r = _run("from yolo3d.cli import main\nimport sys\ntry:\n    main(['--help'])\nexcept SystemExit as e:\n    sys.exit(e.code)\n")
    assert r.returncode == 0, r.stderr
    for command in ("synth", "show", "eval"):
        assert command in r.stdout


def test_client_imports_nothing_of_the_other_packages():
    """docs/design.md §9: the client owns its response models and imports no project package."""
    r = _run(
        """
        import importlib, pkgutil, sys
        import yolo3d.client
        for info in pkgutil.walk_packages(yolo3d.client.__path__, "yolo3d.client."):
            importlib.import_module(info.name)
        from yolo3d.client import DetectResponse, Yolo3DClient  # the lazy names resolve too
        others = sorted(m for m in sys.modules if m.split(".")[:2] in (
            ["yolo3d", "model"], ["yolo3d", "server"], ["yolo3d", "export"], ["yolo3d", "cli"]))
        assert not others, others
        """
    )
    assert r.returncode == 0, r.stderr
