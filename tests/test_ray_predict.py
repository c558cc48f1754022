"""`yolo3d predict --ray`: the served pipeline mapped over frames by Ray Data actors, on a real
local Ray (one for the module, 2 CPUs, its files under pytest's tmp dir), against the plain
`yolo3d predict --model` on the same frames; and Ray staying optional."""
from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.conftest import REPO, SAMPLE_IDS

# Ray is a pinned test tool (the dev extra): without it these tests fail, they do not skip.
needs_ray = pytest.mark.usefixtures("ray_installed")


@pytest.fixture(scope="session")
def ray_installed() -> None:
    if importlib.util.find_spec("ray") is None:
        pytest.fail("Ray is not installed: pip install -c requirements-lock.txt -e '.[dev]' "
                    "(the dev extra pins ray[data,serve])")
# Ray Data's own context warns of its own deprecated fields whenever it is copied.
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:ray.data.context")
# The plain path's threads are its default (all cores), the replicas' one each: results that
# depended on the thread count would show here.
PLAIN = ("--provider", "cpu")
RAY_BLOCKER = textwrap.dedent(
    """
    import importlib.abc, sys

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] == "ray":
                raise ImportError(f"No module named {name!r} (blocked in this test)")
            return None

    sys.meta_path.insert(0, Block())
    """
)


def _yolo3d(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """`python -m yolo3d.cli ARGS` from the repository -> its completed process (text)."""
    return subprocess.run([sys.executable, "-m", "yolo3d.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, **(env or {})})


def _files(folder: Path) -> dict[str, bytes]:
    """A folder's result files -> {name: bytes}."""
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.txt"))}


@pytest.fixture(scope="module")
def ray_address(tmp_path_factory) -> str:
    """The GCS address of one local Ray (2 CPUs) that this process starts for the module and
    stops after it; the commands under test join it with --ray ADDRESS."""
    from yolo3d.ray_cluster import connected

    # A short folder: Ray's socket paths below it must stay under the 107 bytes Linux allows.
    temp = tmp_path_factory.mktemp("ray")
    before = os.environ.get("RAY_TMPDIR")
    os.environ["RAY_TMPDIR"] = str(temp)
    try:
        with connected("local", ("data",), num_cpus=2, log_to_driver=False) as cluster:
            assert cluster.local and cluster.cpus == 2
            address = cluster.ray.get_runtime_context().gcs_address
            # Loopback only, as a Ray started for one command must be (a test that imported
            # ray before this fixture ran would have fixed the machine's address instead).
            assert address.startswith("127.0.0.1:"), address
            yield address
    finally:
        if before is None:
            os.environ.pop("RAY_TMPDIR", None)
        else:
            os.environ["RAY_TMPDIR"] = before


@pytest.fixture
def split(tmp_path) -> Path:
    """A list file of the three sample frames."""
    path = tmp_path / "frames.txt"
    path.write_text("".join(f"{fid}\n" for fid in SAMPLE_IDS))
    return path


@needs_ray
def test_ray_writes_the_plain_commands_files_byte_for_byte(ray_address, kitti_root, split,
                                                           tmp_path):
    plain, on_ray = tmp_path / "plain", tmp_path / "ray"
    r = _yolo3d("predict", "--data", str(kitti_root), "--split", str(split), "--out", str(plain),
                *PLAIN)
    assert r.returncode == 0, r.stderr
    r = _yolo3d("predict", "--data", str(kitti_root), "--split", str(split), "--out", str(on_ray),
                "--provider", "cpu", "--ray", ray_address, "--replicas", "2",
                "--cpus-per-replica", "1")
    assert r.returncode == 0, r.stderr
    assert f"wrote 3 result files to {on_ray}" in r.stdout
    assert "on Ray: 2 replicas x 1 CPU of 2" in r.stderr
    assert "ran on CPUExecutionProvider fp32" in r.stderr
    expected = _files(plain)
    assert sorted(expected) == [f"{fid}.txt" for fid in SAMPLE_IDS]
    assert sum(len(b.splitlines()) for b in expected.values()) >= 5  # boxes to compare
    assert _files(on_ray) == expected


@needs_ray
def test_a_corrupt_frame_is_named_and_the_others_finish_on_both_paths(ray_address, kitti_root,
                                                                      split, tmp_path):
    data = tmp_path / "kitti"
    shutil.copytree(kitti_root, data)
    scan = data / "training" / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:1000])  # not a whole number of 16-byte points
    runs = {}
    for name, extra in (("plain", ()), ("ray", ("--ray", ray_address, "--replicas", "2"))):
        out = tmp_path / name
        r = _yolo3d("predict", "--data", str(data), "--split", str(split), "--out", str(out),
                    *PLAIN, *extra)
        assert r.returncode == 2, r.stderr
        line = r.stderr.strip().splitlines()[-1]
        assert line.startswith(f"yolo3d predict: error: 1 of 3 frames failed (000001); the other "
                               f"2 result files are in {out}. 000001: {scan}: 1000 bytes"), line
        assert "Traceback" not in r.stderr
        runs[name] = _files(out)
    assert sorted(runs["plain"]) == ["000000.txt", "000002.txt"]
    assert runs["ray"] == runs["plain"]


@needs_ray
def test_in_process_run_reports_a_missing_frame_and_writes_the_rest(ray_address, kitti_root,
                                                                    tmp_path):
    from yolo3d.model.results import FramesFailed
    from yolo3d.ray_predict import predict_on_ray

    with pytest.raises(FramesFailed) as e:
        predict_on_ray(kitti_root, ["000002", "999999", "000000"], tmp_path, provider="cpu",
                       replicas=1, progress=False)
    assert list(e.value.failures) == ["999999"]
    assert "999999.bin" in e.value.failures["999999"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000000.txt", "000002.txt"]
    run = predict_on_ray(kitti_root, ["000002"], tmp_path / "again", provider="cpu",
                         score_threshold=0.99, progress=False)
    assert (run.frames, run.replicas) == (1, 1)
    # Nothing scores 0.99 here: the threshold reached the actors.
    assert (tmp_path / "again" / "000002.txt").read_bytes() == b""


def test_the_pool_is_sized_to_the_cpus_and_refused_past_a_local_rays():
    from yolo3d.ray_cluster import Cluster
    from yolo3d.ray_predict import replicas_for

    local, remote = Cluster(None, 2, True), Cluster(None, 2, False)
    assert replicas_for(local, None, 1) == 2
    assert replicas_for(local, None, 2) == 1
    assert replicas_for(local, 1, 2) == 1
    # A running cluster may scale up to hold it; a Ray started for the run never would.
    assert replicas_for(remote, 4, 1) == 4
    for replicas, cpus in ((3, 1), (None, 3), (2, 2)):
        with pytest.raises(ValueError, match="CPUs; the Ray started here has 2"):
            replicas_for(local, replicas, cpus)
    with pytest.raises(ValueError, match="must be >= 1"):
        replicas_for(local, 0, 1)


def test_ray_flags_without_ray_and_a_checkpoint_with_ray_are_one_line(kitti_root, split,
                                                                      tmp_path):
    r = _yolo3d("predict", "--data", str(kitti_root), "--split", str(split), "--out",
                str(tmp_path), "--replicas", "2")
    assert r.returncode == 2
    assert r.stderr.strip() == ("yolo3d predict: error: --replicas and --cpus-per-replica size "
                                "the actors of --ray")
    r = _yolo3d("predict", "--data", str(kitti_root), "--split", str(split), "--out",
                str(tmp_path), "--ray", "--checkpoint", "x.pt")
    assert r.returncode == 2 and "--checkpoint runs in this process" in r.stderr


def test_ray_stays_optional(kitti_root, split, tmp_path):
    """The command line and the Ray modules import without Ray; asking for --ray without it
    installed is one line naming the extra, for predict and serve alike."""
    code = RAY_BLOCKER + textwrap.dedent(
        """
        import contextlib, io
        import yolo3d.cli, yolo3d.ray_cluster, yolo3d.ray_predict, yolo3d.server.ray_serve
        from yolo3d.cli import main
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                main(["--help"])
            except SystemExit as e:
                assert e.code == 0, e.code
        assert not [m for m in sys.modules if m.split(".")[0] == "ray"]
        sys.exit(main(sys.argv[1:]))
        """
    )
    for argv in (["predict", "--data", str(kitti_root), "--split", str(split), "--out",
                  str(tmp_path / "out"), "--ray"],
                 ["serve", "--ray", "--port", "0"]):
        r = subprocess.run([sys.executable, "-c", code, *argv], cwd=REPO, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1, r.stderr
        assert lines[0].startswith(f"yolo3d {argv[0]}: error: Ray is not installed"), lines
        assert lines[0].endswith("install it with pip install 'yolo3d[ray]'"), lines
    assert not (tmp_path / "out").exists()  # refused before anything ran
