"""The Docker image, proved without a Docker engine (this project's machines have none).

The Dockerfile is parsed, not retyped. Its `cpu` target (the default) is then carried out on this
machine instruction by instruction: the `source` stage's COPYs, filtered by .dockerignore, lay
the build context in a temporary "image" folder; the builder's RUN lines (docker/build-venv.sh,
with docker/requirements-cpu.txt) build the venv there from a fresh interpreter, with no torch;
the runtime stage's ENV, WORKDIR, ENTRYPOINT + CMD start the service from outside the repository,
so it serves the installed package and the bundle inside it; then a real KITTI frame goes
through it and the HEALTHCHECK's own command is run against it.

What this cannot prove, and docs/docker.md says so: the base images themselves (their Python
build, their system libraries), the user and permissions (useradd is not run here), the GPU
target's install (its lists are only resolved for its platform), and Docker's own behaviour.
"""
from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import tomllib
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from tests.conftest import REPO, package_folders

DOCKERFILE = REPO / "Dockerfile"
DOCKERIGNORE = REPO / ".dockerignore"
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
REQUIREMENTS = {"cpu": REPO / "docker" / "requirements-cpu.txt",
                "gpu": REPO / "docker" / "requirements-gpu.txt"}
FRAME = Path("training") / "velodyne" / "000001.bin"
ONNXRUNTIMES = ("onnxruntime", "onnxruntime-openvino", "onnxruntime-gpu")
# Never in an image: the `train` extra and what only training and export need.
FORBIDDEN = ("torch", "torchvision", "onnx", "nvidia-cudnn-cu13", "nvidia-cuda-runtime")
# glibc of the base images' distributions, for the manylinux tags their pip accepts
GLIBC_MINOR = {"bookworm": 36, "trixie": 41, "ubuntu22.04": 35, "ubuntu24.04": 39}
READY_TIMEOUT_S = 240


# ---- a small Dockerfile reader -------------------------------------------------------------------

@dataclass
class Instruction:
    keyword: str
    args: str
    line: int


@dataclass
class Stage:
    name: str
    base: str
    instructions: list[Instruction] = field(default_factory=list)

    def all(self, keyword: str) -> list[Instruction]:
        return [i for i in self.instructions if i.keyword == keyword]

    def one(self, keyword: str) -> Instruction:
        found = self.all(keyword)
        assert len(found) == 1, f"stage {self.name}: expected one {keyword}, found {len(found)}"
        return found[0]


def logical_lines(text: str) -> list[tuple[int, str]]:
    """(first line number, instruction) with continuations joined and comment lines dropped,
    as Docker reads them (a comment line inside a continued instruction is skipped too)."""
    out, buf, start = [], [], 0
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if not buf:
            start = n
        if line.endswith("\\"):
            buf.append(line[:-1].strip())
            continue
        buf.append(line)
        out.append((start, " ".join(buf)))
        buf = []
    assert not buf, "the Dockerfile ends inside a continued instruction"
    return out


def parse_dockerfile(text: str) -> tuple[dict[str, str], list[Stage]]:
    """Global ARG defaults, and the stages in order, their FROM with those ARGs expanded."""
    global_args: dict[str, str] = {}
    stages: list[Stage] = []
    for n, line in logical_lines(text):
        keyword, _, args = line.partition(" ")
        keyword, args = keyword.upper(), args.strip()
        if keyword == "FROM":
            words = args.split()
            words = [w for w in words if not w.startswith("--platform")]
            base = re.sub(r"\$\{(\w+)\}|\$(\w+)",
                          lambda m: global_args[m.group(1) or m.group(2)], words[0])
            name = words[2] if len(words) == 3 and words[1].upper() == "AS" else str(len(stages))
            stages.append(Stage(name, base))
        elif not stages:
            assert keyword == "ARG", f"line {n}: only ARG may come before the first FROM"
            key, _, value = args.partition("=")
            global_args[key] = value
        else:
            stages[-1].instructions.append(Instruction(keyword, args, n))
    return global_args, stages


def exec_form(args: str) -> list[str]:
    """An instruction's exec (JSON) form; the shell form is refused: PID 1 must be the service."""
    assert args.startswith("["), f"expected the exec (JSON) form, got {args!r}"
    value = json.loads(args)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value)
    return value


def env_pairs(args: str) -> list[tuple[str, str]]:
    """ENV key=value pairs (the `ENV key value` form is legacy and refused)."""
    pairs = []
    for word in shlex.split(args):
        key, eq, value = word.partition("=")
        assert eq, f"ENV {args!r}: use the key=value form"
        pairs.append((key, value))
    return pairs


def copy_args(args: str) -> tuple[dict[str, str], list[str], str]:
    """COPY's options, sources and destination."""
    words = shlex.split(args)
    options = {}
    while words and words[0].startswith("--"):
        key, _, value = words.pop(0)[2:].partition("=")
        options[key] = value
    if words and words[0].startswith("["):
        words = json.loads(" ".join(words))
    return options, words[:-1], words[-1]


def healthcheck_command(stage: Stage) -> list[str]:
    args = stage.one("HEALTHCHECK").args
    words = args.split()
    while words[0].startswith("--"):
        words.pop(0)
    assert words[0] == "CMD", f"HEALTHCHECK {args!r}"
    return exec_form(args[args.index("CMD") + 3:].strip())


def stage_env(stage: Stage) -> dict[str, str]:
    return {k: v for i in stage.all("ENV") for k, v in env_pairs(i.args)}


GLOBAL_ARGS, STAGES = parse_dockerfile(DOCKERFILE.read_text())
STAGE = {s.name: s for s in STAGES}


# ---- .dockerignore, as Docker's pattern matcher reads it -----------------------------------------

def _pattern_regex(pattern: str) -> re.Pattern:
    """Go filepath.Match plus `**` (any number of folders), as moby/patternmatcher has it."""
    out, i = "", 0
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**/", i):
            out += "(?:.*/)?"
            i += 3
            continue
        if pattern.startswith("**", i):
            out += ".*"
            i += 2
            continue
        out += {"*": "[^/]*", "?": "[^/]"}.get(c) or (c if c == "[" or c == "]" else re.escape(c))
        i += 1
    return re.compile(out + "$")


def dockerignore_rules() -> list[tuple[bool, re.Pattern]]:
    rules = []
    for raw in DOCKERIGNORE.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = os.path.normpath(line.lstrip("!").strip()).lstrip("/")
        rules.append((negate, _pattern_regex(pattern)))
    return rules


def ignored(rel: str, rules) -> bool:
    """Whether context path `rel` is left out: the last rule matching it or a parent decides."""
    parts = rel.split("/")
    candidates = ["/".join(parts[:k]) for k in range(1, len(parts) + 1)]
    verdict = False
    for negate, rx in rules:
        if any(rx.match(c) for c in candidates):
            verdict = not negate
    return verdict


def copy_from_context(src: str, dest: Path, rules) -> None:
    """What `COPY src dest` takes from the build context: src filtered by .dockerignore."""
    path = REPO / src
    assert path.exists(), f"COPY {src}: not in the repository"
    rel = os.path.normpath(src)
    assert not ignored(rel, rules), f"COPY {src}, but .dockerignore leaves it out of the context"
    if path.is_file():
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, dest)
        return
    for file in sorted(path.rglob("*")):
        file_rel = file.relative_to(REPO).as_posix()
        if file.is_file() and not ignored(file_rel, rules):
            target = dest / file.relative_to(path)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(file, target)


# ---- requirement lists ---------------------------------------------------------------------------

def pins(target: str, environment: dict | None = None) -> dict[str, Version]:
    """The list's pins that apply in `environment` (default: this machine), name -> version."""
    out = {}
    for raw in REQUIREMENTS[target].read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        spec = list(req.specifier)
        assert len(spec) == 1 and spec[0].operator == "==", f"{target}: {line!r} is not an == pin"
        if req.marker is None or req.marker.evaluate(environment):
            name = canonicalize_name(req.name)
            assert name not in out, f"{target}: {name} is pinned twice for one machine"
            out[name] = Version(spec[0].version)
    return out


def target_environment(machine: str, python: str) -> dict:
    env = default_environment()
    env.update(platform_machine=machine, python_version=python, python_full_version=python + ".0",
               sys_platform="linux", platform_system="Linux", os_name="posix")
    return env


def project_requirements() -> list[Requirement]:
    """What the installed service needs: the core dependencies and the `serve` extra."""
    return [Requirement(r) for r in PYPROJECT["project"]["dependencies"]
            + PYPROJECT["project"]["optional-dependencies"]["serve"]]


def python_of_image(base: str) -> str:
    """python:3.11-slim-trixie -> 3.11."""
    m = re.match(r"(?:docker\.io/)?(?:library/)?python:(\d+\.\d+)", base)
    assert m, f"{base} is not an official Python image"
    return m.group(1)


def distribution_of(base: str) -> str:
    for name in GLIBC_MINOR:
        if base.endswith(name) or f"-{name}" in base:
            return name
    raise AssertionError(f"name the distribution (one of {sorted(GLIBC_MINOR)}) in the tag {base}")


def builder_runs(stage: Stage) -> list[list[str]]:
    """The builder's RUN lines; each must be a docker/build-venv.sh call (nothing else is done to
    the venv, so nothing is left out by running just these)."""
    runs = [shlex.split(i.args) for i in stage.all("RUN")]
    for words in runs:
        assert words[:2] == ["sh", "docker/build-venv.sh"], (
            f"stage {stage.name}: RUN {shlex.join(words)} is not docker/build-venv.sh; "
            "tests/test_dockerfile.py runs the builder's RUN lines and knows only that script")
    return runs


# ---- static checks: the file, the lists, the context ---------------------------------------------

def test_targets_and_the_default_one():
    names = [s.name for s in STAGES]
    assert names[-1] == "cpu", "`docker build .` builds the last stage; it must be the cpu target"
    for name in ("source", "cpu-builder", "cpu", "gpu-builder", "gpu"):
        assert name in names
    assert STAGE["source"].base == "scratch"
    assert STAGE["cpu"].base == STAGE["cpu-builder"].base  # the venv's interpreter is the runtime's
    assert python_of_image(STAGE["cpu"].base) == "3.11"
    assert "slim" in STAGE["cpu"].base
    gpu_base = STAGE[STAGE["gpu"].base].base if STAGE["gpu"].base in STAGE else STAGE["gpu"].base
    assert re.match(r"nvidia/cuda:\d+\.\d+\.\d+-cudnn-runtime-ubuntu\d+\.\d+$", gpu_base), gpu_base
    assert STAGE["gpu-builder"].base == STAGE["gpu"].base


def test_both_targets_run_the_service_the_same_way():
    cpu, gpu = STAGE["cpu"], STAGE["gpu"]
    for keyword in ("ENTRYPOINT", "CMD", "HEALTHCHECK", "EXPOSE", "USER", "WORKDIR"):
        assert cpu.one(keyword).args == gpu.one(keyword).args, keyword
    env = stage_env(cpu)
    assert env == stage_env(gpu)
    assert exec_form(cpu.one("ENTRYPOINT").args) + exec_form(cpu.one("CMD").args) == \
        ["yolo3d", "serve"]
    assert cpu.one("EXPOSE").args == env["YOLO3D_PORT"] == "8000"
    assert env["YOLO3D_HOST"] == "0.0.0.0"
    assert env["PYTHONUNBUFFERED"] == "1"
    assert env["PATH"].startswith(env["VIRTUAL_ENV"] + "/bin:")
    user = cpu.one("USER").args.split(":")[0]
    assert user not in ("0", "root"), "the service must not run as root"
    for stage, builder in ((cpu, "cpu-builder"), (gpu, "gpu-builder")):
        copies = [copy_args(i.args) for i in stage.all("COPY")]
        assert ({"from": builder}, [env["VIRTUAL_ENV"]], env["VIRTUAL_ENV"]) in copies
        for words in builder_runs(STAGE[builder]):
            assert words[-1] == env["VIRTUAL_ENV"]
    assert "/readyz" in " ".join(healthcheck_command(cpu))


def test_builders_use_the_pinned_lists():
    for target in ("cpu", "gpu"):
        builder = STAGE[f"{target}-builder"]
        runs = builder_runs(builder)
        assert [w[2] for w in runs] == ["deps", "project"]
        assert runs[0][4] == f"docker/requirements-{target}.txt"
        # the builder takes its own list and the script, so the other list's edits keep its cache
        copied = {os.path.normpath(src) for i in builder.all("COPY")
                  for src in copy_args(i.args)[1] if "from" not in copy_args(i.args)[0]}
        assert copied == {"docker/build-venv.sh", "docker/requirements-build.txt",
                          f"docker/requirements-{target}.txt"}


def test_requirement_lists_are_exact_torch_free_and_agree():
    x86 = {t: pins(t, target_environment("x86_64", "3.11")) for t in REQUIREMENTS}
    arm = pins("cpu", target_environment("aarch64", "3.11"))
    for listed in (x86["cpu"], x86["gpu"], arm):
        for name in FORBIDDEN:
            assert name not in listed, f"{name} must not be in an image"
        assert sum(name in listed for name in ONNXRUNTIMES) == 1, \
            "exactly one onnxruntime build per environment (they replace each other)"
    assert "onnxruntime-openvino" in x86["cpu"] and "onnxruntime" in arm
    assert "onnxruntime-gpu" in x86["gpu"]
    # apart from onnxruntime and its own dependencies, the two images hold the same versions
    only_openvino = {"onnxruntime-openvino", "sympy", "mpmath"}
    common = set(x86["cpu"]) - only_openvino
    assert common == set(x86["gpu"]) - {"onnxruntime-gpu"}
    for name in common:
        assert x86["cpu"][name] == x86["gpu"][name], name


@pytest.mark.parametrize("target", ["cpu", "gpu"])
def test_pins_meet_pyproject(target):
    """Each core and `serve` requirement of pyproject.toml is pinned, at a version it accepts; an
    onnxruntime requirement is met by the list's onnxruntime build."""
    listed = pins(target, target_environment("x86_64", "3.11"))
    for req in project_requirements():
        name = canonicalize_name(req.name)
        if name == "onnxruntime":
            name = next(n for n in ONNXRUNTIMES if n in listed)
        assert name in listed, (f"pyproject.toml requires {req}; pin it in "
                                f"{REQUIREMENTS[target].relative_to(REPO)}")
        assert req.specifier.contains(listed[name], prereleases=True), \
            f"{REQUIREMENTS[target].name} pins {name}=={listed[name]}, pyproject wants {req}"


def test_source_stage_holds_the_whole_project():
    dests = set()
    for i in STAGE["source"].all("COPY"):
        options, sources, dest = copy_args(i.args)
        assert not options
        for src in sources:
            dests.add(os.path.normpath(src))
    need = {"pyproject.toml", PYPROJECT["project"]["readme"]}
    assert need <= dests, f"the source stage lacks {sorted(need - dests)}"
    # Each package's folder (yolo3d.model.eval is model/eval/) lies in a copied folder.
    lacking = [f for f in package_folders().values() if not any(f == d or f.startswith(d + "/") for d in dests)]
    assert not lacking, f"the source stage lacks {lacking}"


def test_dockerignore_keeps_the_context_small_and_the_copies_whole():
    rules = dockerignore_rules()
    for stage in STAGES:
        for i in stage.all("COPY"):
            options, sources, _ = copy_args(i.args)
            if "from" not in options:
                for src in sources:
                    assert not ignored(os.path.normpath(src), rules), f"COPY {src}: ignored"
    bundle = REPO / "server" / "bundles" / "default"
    for file in bundle.iterdir():
        assert not ignored(file.relative_to(REPO).as_posix(), rules), f"{file.name} left out"
    for junk in (".venv/bin/python", ".git/HEAD", "data/synth/training/velodyne/000000.bin",
                 "runs/fast/last.pt", "out/x.png", "checkpoints/fast_synth_1h.pt",
                 "server/__pycache__/app.cpython-311.pyc", ".pytest_cache/v/cache/lastfailed",
                 ".ruff_cache/x", "yolo3d.egg-info/PKG-INFO", "tests/conftest.py",
                 "benchmarks/bench_pipeline.py", "model/build/lib/x.py",
                 "samples/kitti/training/velodyne/000001.bin", "requirements-lock.txt"):
        assert ignored(junk, rules), f"{junk} would be sent to the builder"


@pytest.mark.parametrize("target,machine", [("gpu", "x86_64"), ("cpu", "aarch64")])
def test_lists_resolve_closed_for_their_image(target, machine, tmp_path):
    """The lists this machine does not install: resolved (metadata only, no install) by pip for
    the image's Python and platform. The resolution must be exactly the pins (the list is
    closed), and for the GPU image onnxruntime-gpu's CUDA major must be the base image's."""
    builder = STAGE[f"{target}-builder"]
    interpreter = builder_runs(builder)[0][3]
    if target == "cpu":
        python = python_of_image(builder.base)
    else:
        m = re.fullmatch(r"python(\d+\.\d+)", interpreter)
        assert m, f"the gpu builder runs {interpreter}; name the version (python3.12)"
        python = m.group(1)
    base = STAGE[builder.base].base if builder.base in STAGE else builder.base
    glibc = GLIBC_MINOR[distribution_of(base)]
    listed = pins(target, target_environment(machine, python))
    # pip evaluates markers for the interpreter it runs on: evaluate them here for the target
    req_file = tmp_path / "requirements.txt"
    req_file.write_text("".join(f"{n}=={v}\n" for n, v in listed.items()))
    platforms = [f"manylinux_2_{m}_{machine}" for m in range(glibc, 16, -1)]
    platforms += [f"manylinux2014_{machine}", f"linux_{machine}"]
    tag = "cp" + python.replace(".", "")
    cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet",
           "--target", str(tmp_path / "unused"), "--report", str(tmp_path / "report.json"),
           "--only-binary=:all:", "--python-version", python, "--implementation", "cp",
           "--abi", tag, "--abi", "abi3", "--abi", "none", "-r", str(req_file)]
    for p in platforms:
        cmd += ["--platform", p]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{REQUIREMENTS[target].name} does not resolve for {python} " \
                              f"{machine}:\n{r.stderr[-3000:]}"
    report = json.loads((tmp_path / "report.json").read_text())
    resolved = {canonicalize_name(i["metadata"]["name"]): Version(i["metadata"]["version"])
                for i in report["install"]}
    assert resolved == listed, (f"pip adds {sorted(set(resolved) - set(listed))}, "
                                f"changes {[n for n in listed if resolved.get(n) != listed[n]]}")
    if target == "gpu":
        meta = next(i["metadata"] for i in report["install"]
                    if canonicalize_name(i["metadata"]["name"]) == "onnxruntime-gpu")
        cudart = [Requirement(r) for r in meta.get("requires_dist", [])
                  if r.startswith("nvidia-cuda-runtime")]
        assert cudart, "onnxruntime-gpu no longer names its CUDA runtime; check the base image"
        want_major = int(str(next(iter(cudart[0].specifier)).version).split(".")[0])
        base_major = int(re.search(r"nvidia/cuda:(\d+)\.", base).group(1))
        assert base_major == want_major, \
            f"onnxruntime-gpu=={listed['onnxruntime-gpu']} needs CUDA {want_major}, base is {base}"


# ---- the cpu target, carried out here ------------------------------------------------------------

def _interpreter(version: str) -> str:
    """An interpreter of the image's Python version, outside any venv."""
    base = getattr(sys, "_base_executable", sys.executable)
    if f"{sys.version_info.major}.{sys.version_info.minor}" == version:
        return base
    found = shutil.which(f"python{version}")
    assert found, f"the cpu image runs Python {version}; this test needs python{version} here"
    return found


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Image:
    """The `cpu` target laid out under `root` (image path /x is root/x), built and started."""

    def __init__(self, root: Path):
        self.root = root
        self.log = root.parent / "server.log"
        self.proc: subprocess.Popen | None = None

    def path(self, image_path: str) -> Path:
        return self.root / image_path.lstrip("/")

    def map_token(self, word: str) -> str:
        return str(self.path(word)) if word.startswith("/") else word

    def build(self) -> None:
        rules = dockerignore_rules()
        python = _interpreter(python_of_image(STAGE["cpu"].base))
        for stage in (STAGE["source"], STAGE["cpu-builder"], STAGE["cpu"]):
            workdir = "/"
            env = dict(os.environ)
            env.pop("PIP_NO_CACHE_DIR", None)
            for i in stage.instructions:
                if i.keyword == "WORKDIR":
                    workdir = os.path.join(workdir, i.args)
                    self.path(workdir).mkdir(parents=True, exist_ok=True)
                elif i.keyword == "COPY":
                    options, sources, dest = copy_args(i.args)
                    dest = os.path.join(workdir, dest)
                    for src in sources:
                        if "from" in options:  # another stage's files, already under root
                            assert options["from"] in STAGE, i.args
                            target = self.path(dest)
                            if self.path(src) != target:
                                shutil.copytree(self.path(src), target, dirs_exist_ok=True)
                        else:
                            into = self.path(dest)
                            if dest.endswith("/") or len(sources) > 1:
                                into = into / Path(src).name if (REPO / src).is_file() else into
                            copy_from_context(src, into, rules)
                elif i.keyword == "ENV" and stage.name != "cpu":
                    # the builder's pip settings apply, except the cache: the test may use it
                    env.update((k, v) for k, v in env_pairs(i.args) if k != "PIP_NO_CACHE_DIR")
                elif i.keyword == "RUN":
                    if stage.name == "cpu":
                        # user creation needs root and changes this machine: not done here
                        assert i.args.startswith("groupadd "), f"unexpected RUN {i.args!r}"
                        continue
                    words = shlex.split(i.args)
                    words = [self.map_token(w) for w in words]
                    words = [python if w == "python3" else w for w in words]
                    r = subprocess.run(words, cwd=self.path(workdir), env=env,
                                       capture_output=True, text=True, timeout=900)
                    assert r.returncode == 0, (f"RUN {i.args} (line {i.line}) failed:\n"
                                               f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
            if stage.name == "cpu":
                self.workdir = self.path(workdir)

    def env(self, port: int) -> dict[str, str]:
        """The runtime stage's ENV over this machine's environment, less what would let the
        service find the repository or another venv."""
        env = {k: v for k, v in os.environ.items()
               if not k.startswith(("PYTHON", "YOLO3D_", "VIRTUAL_ENV", "CONDA"))}
        for key, value in env_pairs(" ".join(i.args for i in STAGE["cpu"].all("ENV"))):
            value = ":".join(self.map_token(part) for part in value.split(":"))
            env[key] = re.sub(r"\$\{?(\w+)\}?", lambda m: env.get(m.group(1), ""), value)
        env["HOME"] = str(self.workdir)
        env["YOLO3D_PORT"] = str(port)
        return env

    @property
    def venv(self) -> Path:
        return self.path(stage_env(STAGE["cpu"])["VIRTUAL_ENV"])

    def python(self, *args: str, **kw) -> subprocess.CompletedProcess:
        return subprocess.run([str(self.venv / "bin" / "python"), "-I", *args],
                              cwd=self.workdir, capture_output=True, text=True, timeout=120, **kw)


@pytest.fixture(scope="module")
def image(tmp_path_factory) -> Image:
    img = Image(tmp_path_factory.mktemp("docker") / "image")
    img.build()
    return img


@pytest.fixture(scope="module")
def served(image):
    """The image's ENTRYPOINT + CMD, run with its ENV and WORKDIR on a free port, until ready."""
    port = _free_port()
    env = image.env(port)
    command = exec_form(STAGE["cpu"].one("ENTRYPOINT").args) + exec_form(STAGE["cpu"].one("CMD").args)
    exe = shutil.which(command[0], path=env["PATH"])
    assert exe and Path(exe).is_relative_to(image.venv), f"{command[0]} resolves to {exe}"
    assert not image.workdir.is_relative_to(REPO)
    log = open(image.log, "w")
    proc = subprocess.Popen(command, cwd=image.workdir, env=env, stdout=log,
                            stderr=subprocess.STDOUT)
    image.proc = proc
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + READY_TIMEOUT_S
    try:
        while True:
            assert proc.poll() is None, f"the service exited ({proc.returncode}):\n" \
                                        f"{image.log.read_text()[-4000:]}"
            try:
                with urllib.request.urlopen(base + "/readyz", timeout=5) as r:
                    if r.status == 200:
                        break
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            assert time.monotonic() < deadline, f"not ready in {READY_TIMEOUT_S} s:\n" \
                                                f"{image.log.read_text()[-4000:]}"
            time.sleep(0.5)
        yield base, port, env
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        log.close()


def _get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=30) as r:
        return json.loads(r.read())


def test_image_venv_is_exactly_the_pins_without_torch(image):
    r = image.python("-m", "pip", "list", "--format=json", "--disable-pip-version-check")
    assert r.returncode == 0, r.stderr
    installed = {canonicalize_name(p["name"]): Version(p["version"]) for p in json.loads(r.stdout)}
    for bootstrap in ("pip", "setuptools"):  # what `python -m venv` puts in every venv
        installed.pop(bootstrap, None)
    want = {**pins("cpu"), "yolo3d": Version(PYPROJECT["project"]["version"])}
    assert installed == want
    r = image.python("-c", "import torch")
    assert r.returncode != 0 and "No module named 'torch'" in r.stderr
    r = image.python("-c", "import onnxruntime as o, yolo3d.server as s; "
                           "print(o.get_available_providers()); print(s.__file__)")
    assert r.returncode == 0, r.stderr
    providers, where = r.stdout.splitlines()
    if "onnxruntime-openvino" in pins("cpu"):
        assert "OpenVINOExecutionProvider" in providers
    assert Path(where).is_relative_to(image.venv), "the package must come from the image's venv"
    assert (Path(where).parent / "bundles" / "default" / "model.json").is_file()


def test_the_project_installs_one_top_level_package(image):
    """What the wheel puts in site-packages (its RECORD): yolo3d/ and its metadata, and the
    console script; no `model`, `server`, `client` or `export` that another package could
    collide with."""
    site = next(image.venv.glob("lib/python*/site-packages"))
    (record,) = site.glob("yolo3d-*.dist-info/RECORD")
    tops = {Path(line.split(",")[0]).parts[0] for line in record.read_text().splitlines()}
    tops = {t for t in tops if not t.endswith(".dist-info") and t != ".."}  # ../../bin/yolo3d
    assert tops == {"yolo3d"}, tops
    for sub in ("model", "export", "server", "client"):
        assert (site / "yolo3d" / sub / "__init__.py").is_file(), sub


def test_serves_on_all_interfaces(served):
    """YOLO3D_HOST=0.0.0.0 took effect: the socket is bound to every address, not loopback."""
    _, port, _ = served
    listening = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for row in Path(table).read_text().splitlines()[1:]:
            local, state = row.split()[1], row.split()[3]
            address, hexport = local.rsplit(":", 1)
            if state == "0A" and int(hexport, 16) == port:  # 0A: LISTEN
                listening.add(address)
    assert listening and listening <= {"00000000", "0" * 32}, listening


def test_serves_the_shipped_bundle_on_openvino(served, image):
    base, _, _ = served
    info = _get(base + "/v1/model")
    site = next(image.venv.glob("lib/python*/site-packages"))
    shipped = json.loads((site / "yolo3d" / "server" / "bundles" / "default" / "model.json")
                         .read_text())
    assert info["name"] == shipped["name"]
    assert info["manifest"] == shipped
    if "onnxruntime-openvino" in pins("cpu"):  # `auto` picks the OpenVINO EP in this image
        assert info["provider"] == "openvino", info["runtime"]


def test_serves_what_the_bundle_finds_in_a_real_kitti_frame(served, kitti_root):
    """A real frame through the image's service gives the shipped bundle's detections as this
    process runs them (onnxruntime's CPU EP, fp32), to the rounding of the image's runtime.
    What the model finds in a frame (frame 000001's one labelled car is 58 m away, and is
    missed) is the model card's business; this checks that the image serves that model."""
    from yolo3d.server.pipeline import Pipeline

    base, _, _ = served
    frame = kitti_root / FRAME
    body = frame.read_bytes()
    points = np.fromfile(frame, dtype=np.float32).reshape(-1, 4)
    threshold = _get(base + "/v1/model")["manifest"]["config"]["score_threshold"]
    request = urllib.request.Request(base + "/v1/detect", data=body, method="POST",
                                     headers={"Content-Type": "application/octet-stream"})
    with urllib.request.urlopen(request, timeout=120) as r:
        assert r.status == 200
        answer = json.loads(r.read())
    assert answer["points"]["received"] == len(points)
    served_dets = answer["detections"]
    assert served_dets and all(d["score"] >= threshold for d in served_dets), served_dets
    # Another runtime or precision moves scores by far less than this margin.
    margin = 0.05
    pipeline = Pipeline(provider="cpu", precision="fp32")
    here = pipeline.detect(points, score_threshold=threshold - margin).detections
    names = [pipeline.config.classes[c] for c in here.classes]
    for d in served_dets:
        near = [i for i in range(len(here)) if names[i] == d["class"] and np.linalg.norm(
            here.boxes[i, :3] - [d["x"], d["y"], d["z"]]) < 0.1]
        assert near and abs(here.scores[near[0]] - d["score"]) < margin, (d, here)
    sure = int((here.scores >= threshold + margin).sum())
    assert len(served_dets) >= sure, (served_dets, here)


def test_healthcheck_command_passes_and_fails(served):
    base, port, env = served
    command = healthcheck_command(STAGE["cpu"])
    r = subprocess.run(command, env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    closed = dict(env, YOLO3D_PORT=str(_free_port()))  # nothing listens there
    r = subprocess.run(command, env=closed, capture_output=True, text=True, timeout=30)
    assert r.returncode == 1, "Docker reads exit 1 as unhealthy"


def test_stops_cleanly_on_sigterm(served, image):
    """`docker stop` sends SIGTERM to PID 1, the service itself (exec-form ENTRYPOINT): it shuts
    down gracefully well inside Docker's 10 s grace period and exits 0 (`yolo3d serve` turns
    the signal uvicorn re-raises after draining into a clean exit)."""
    proc = image.proc
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    code = proc.wait(timeout=40)
    log = image.log.read_text()
    assert code == 0, log[-3000:]
    assert time.monotonic() - t0 < 10
    assert "Application shutdown complete" in log, log[-3000:]
