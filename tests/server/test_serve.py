"""server/serve.py: a wrong setting is one line naming where it came from, before any port is
bound or model loaded. (Serving itself, workers and SIGTERM: tests/server/test_app.py.)"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.conftest import REPO
from yolo3d.server.serve import serve


def _yolo3d_serve(*args, env=None):
    return subprocess.run([sys.executable, "-m", "yolo3d.cli", "serve", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, **(env or {})})


def test_a_bad_variable_is_one_line_that_names_it():
    r = _yolo3d_serve(env={"YOLO3D_PROVIDER": "bogus"})
    assert r.returncode == 2 and "Traceback" not in r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert "YOLO3D_PROVIDER:" in line and "'bogus'" in line and "'cpu'" in line


def test_a_bad_flag_is_named_as_the_flag(monkeypatch):
    monkeypatch.setenv("YOLO3D_PORT", "not a port")  # reported too, under its own name
    with pytest.raises(ValueError) as e:
        serve({"precision": "fp64"})
    message = str(e.value)
    assert "\n" not in message
    assert "--precision:" in message and "'fp64'" in message and "YOLO3D_PORT:" in message


def test_a_bad_bundle_is_refused_before_the_port(tmp_path):
    r = _yolo3d_serve("--model", str(tmp_path / "nowhere"), "--port", "1")
    assert r.returncode == 2 and "Traceback" not in r.stderr and "nowhere" in r.stderr
