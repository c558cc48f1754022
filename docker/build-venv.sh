#!/bin/sh
# Builds the service's virtual environment. The Dockerfile's builder stages run this script, and
# tests/test_dockerfile.py runs the very same lines (parsed from the Dockerfile) into a temporary
# folder, so the image and the test install the same way from the same pinned list.
#
#   sh docker/build-venv.sh deps    PYTHON REQUIREMENTS VENV
#   sh docker/build-venv.sh project PYTHON SRC VENV
#
# PYTHON        the interpreter (python3 in the cpu image, python3.12 in the gpu image)
# REQUIREMENTS  the pinned runtime list, docker/requirements-cpu.txt or docker/requirements-gpu.txt
# SRC           the project: pyproject.toml, README.md and the packages (the Dockerfile's `source`)
# VENV          where the venv goes (/opt/yolo3d in the image)
#
# deps:    a new VENV holding exactly the pinned list (--no-deps: nothing unlisted comes in). Two
#          steps so that Docker caches this layer across code changes.
# project: a wheel of SRC, built by the pinned docker/requirements-build.txt in a throwaway venv,
#          goes into VENV (--no-deps: its dependencies are the pinned list); then `pip check`
#          (the list is closed and meets the package's requirements), no torch (the `train` extra
#          never goes into an image), and the installed package imports and finds its bundle.
set -eu
usage() {
    echo "usage: $0 deps PYTHON REQUIREMENTS VENV | $0 project PYTHON SRC VENV" >&2
    exit 2
}
[ "$#" -eq 4 ] || usage
mode=$1
python=$2
venv=$4
here=$(cd "$(dirname "$0")" && pwd)

case "$mode" in
deps)
    "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install --no-deps -r "$3"
    ;;
project)
    src=$3
    work=$(mktemp -d)
    trap 'rm -rf "$work"' EXIT INT TERM
    # built from a copy, so the build leaves nothing (build/, *.egg-info) in SRC
    cp -R "$src" "$work/src"
    "$python" -m venv "$work/build"
    "$work/build/bin/python" -m pip install --no-deps -r "$here/requirements-build.txt"
    "$work/build/bin/python" -m pip check
    "$work/build/bin/python" -m pip wheel --no-deps --no-build-isolation \
        --wheel-dir "$work/wheels" "$work/src"
    "$venv/bin/python" -m pip install --no-deps "$work"/wheels/yolo3d-*.whl
    "$venv/bin/python" -m pip check
    # -I: isolated, so neither the working folder nor PYTHONPATH can stand in for the package
    if "$venv/bin/python" -I -c "import torch" 2>/dev/null; then
        echo "build-venv: torch is importable in $venv; the service image must be torch-free" >&2
        exit 1
    fi
    "$venv/bin/python" -I -c "
import onnxruntime
from yolo3d.server.bundle import load_bundle
b = load_bundle()  # the shipped default bundle, every graph's hash checked
print('build-venv: onnxruntime', onnxruntime.__version__, onnxruntime.get_available_providers())
print('build-venv: default bundle', b.name, b.hash, b.path)
"
    ;;
*)
    usage
    ;;
esac
