"""A model bundle on disk -> a verified `Bundle`, or a `BundleError` that says what is wrong.

A bundle is the folder `yolo3d export` writes (export/bundle.py): `model.json` and the ONNX
graphs it lists with their SHA-256. Loading checks everything that can be checked before a
session is built: the manifest parses and is of our format, its config is a valid `Config`, and
every graph file is present and has the hash the manifest gives. A bundle that fails any check is
refused; nothing is half-loaded. Torch-free (NumPy core + the standard library).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from yolo3d.model.config import Config
from yolo3d.model.manifest import BUNDLE_FORMAT, GRAPHS, MANIFEST, RUNTIME_GRAPHS, sha256

__all__ = ["BUNDLE_FORMAT", "DEFAULT_BUNDLE", "MANIFEST", "Bundle", "BundleError", "load_bundle",
           "sha256"]
# The bundle that ships inside the package: what `yolo3d serve` runs without --model.
DEFAULT_BUNDLE = Path(__file__).resolve().parent / "bundles" / "default"


class BundleError(ValueError):
    """A bundle that cannot be served, with the reason."""


@dataclass(frozen=True)
class Bundle:
    """A verified bundle: its folder, manifest (the parsed model.json) and config."""

    path: Path
    manifest: dict
    config: Config
    manifest_sha256: str

    @property
    def name(self) -> str:
        return str(self.manifest.get("name", self.path.name))

    @property
    def preset(self) -> str:
        return self.config.preset

    @property
    def hash(self) -> str:
        """A short id of exactly this bundle: the manifest's hash (it holds every graph's)."""
        return self.manifest_sha256[:16]

    @property
    def precisions(self) -> tuple[str, ...]:
        return tuple(self.manifest["graphs"])

    def has_graph(self, precision: str, graph: str) -> bool:
        return graph in self.manifest["graphs"].get(precision, {})

    def graph(self, precision: str, graph: str) -> Path:
        """Path of `graph` ("vfe", "3dnet", or a RUNTIME_GRAPHS key) in the `precision`
        variant."""
        try:
            return self.path / self.manifest["graphs"][precision][graph]["file"]
        except KeyError:
            raise BundleError(f"bundle {self.path} has no {precision} {graph} graph; it has "
                              f"{', '.join(self.precisions)}") from None


def load_bundle(path: Path | str | None = None) -> Bundle:
    """Read and verify the bundle in folder `path` (default: the shipped one)."""
    path = Path(path) if path is not None else DEFAULT_BUNDLE
    if not path.is_dir():
        raise BundleError(f"model bundle {path} is not a folder (expected the folder `yolo3d "
                          f"export` wrote, holding {MANIFEST})")
    manifest_path = path / MANIFEST
    if not manifest_path.is_file():
        raise BundleError(f"model bundle {path} has no {MANIFEST}")
    try:
        raw = manifest_path.read_bytes()
        manifest = json.loads(raw)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{manifest_path} is not readable JSON: {e}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        hint = (" (a bundle of an older yolo3d: export its checkpoint again with `yolo3d export`)"
                if isinstance(got, str) and got.startswith("yolo3d-bundle-") else "")
        raise BundleError(f"{manifest_path}: format {got!r}, expected {BUNDLE_FORMAT!r}{hint}")
    try:
        config = Config.from_dict(manifest["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise BundleError(f"{manifest_path}: the config is not valid: {e}") from None
    graphs = manifest.get("graphs")
    if not isinstance(graphs, dict) or "fp32" not in graphs:
        raise BundleError(f"{manifest_path}: no fp32 graphs listed")
    for precision, entry in graphs.items():
        for graph in GRAPHS:
            listed = entry.get(graph) if isinstance(entry, dict) else None
            _check_graph_file(path, manifest_path, precision, graph, listed)
        for graph in RUNTIME_GRAPHS:
            if graph in entry:
                _check_graph_file(path, manifest_path, precision, graph, entry[graph])
    return Bundle(path, manifest, config, hashlib.sha256(raw).hexdigest())


def _check_graph_file(path: Path, manifest_path: Path, precision: str, label: str, item) -> None:
    """A manifest's graph entry {"file", "sha256"}: the file is in the folder, with that hash."""
    try:
        file, want = item["file"], item["sha256"]
    except (KeyError, TypeError):
        raise BundleError(f"{manifest_path}: the {precision} variant lacks its {label} graph or "
                          "its sha256") from None
    target = path / file
    if not isinstance(file, str) or Path(file).name != file or not target.is_file():
        raise BundleError(f"model bundle {path}: {precision} {label} graph {file!r} is missing")
    got = sha256(target)
    if got != want:
        raise BundleError(f"model bundle {path}: {file} does not match its manifest "
                          f"(sha256 {got[:12]}..., manifest says {want[:12]}...): the file "
                          "was changed or damaged after export; re-export the bundle")
