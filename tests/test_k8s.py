"""deploy/k8s, proved without a cluster (this project's machines have none).

Every YAML file there is parsed (yaml.safe_load_all) and linted (yamllint, with
deploy/k8s/.yamllint; any finding fails, warnings included). The two kustomizations,
deploy/k8s (the CPU image) and deploy/k8s/gpu (the GPU overlay), are built here by a small model
of kustomize that knows exactly the fields they use (resources, images, strategic merge patches)
and refuses anything else; every object built, and the two example files that are applied by
hand, is validated against the Kubernetes API schemas with kubernetes-validate in strict mode
(an unknown field is an error) for the oldest and the newest Kubernetes this targets.

Then what a schema cannot see, checked against the code it must agree with: the probe paths are
routes of the FastAPI app (built in-process, no model: /healthz answers, /readyz is 503 until a
model is loaded, both without the API key); the container port is the Service's targetPort,
the probes' port and the port the Dockerfile's image serves on (its ENV YOLO3D_PORT and EXPOSE);
every environment variable is a field of server.settings.Settings and its value passes the
settings' own validation; the pods run as the image's USER, non-root, read-only, no
capabilities; the Secret key the Deployment reads exists in the example Secret and in the
documented `kubectl create secret`; the bundle path is on the read-only model volume; the HPA
targets the Deployment; the resources fit the measured RSS and the admitted uploads; the grace
period covers uvicorn's drain.

What this cannot prove, and docs/deploy.md says so: that a cluster accepts and runs them
(admission, storage classes, the NVIDIA device plugin, kustomize itself: its build is only
modelled here), the image's behaviour with a read-only root, and the GPU figures.
"""
from __future__ import annotations

import copy
import functools
import re
from pathlib import Path

import pytest
import yaml

from tests.conftest import REPO
from tests.test_dockerfile import STAGE, stage_env

try:  # pinned in pyproject.toml's dev extra; missing, every test here fails (none is skipped)
    import kubernetes_validate
    from kubernetes_validate import utils as kubernetes_validate_utils
    from yamllint import linter as yamllint_linter
    from yamllint.config import YamlLintConfig
    MISSING = None
except ImportError as e:  # pragma: no cover - the message is the point
    MISSING = (f"tests/test_k8s.py needs kubernetes-validate and yamllint (pinned in "
               f"pyproject.toml's dev extra, `pip install -c requirements-lock.txt -e "
               f"'.[dev,train,serve]'`): {e}")

K8S = REPO / "deploy" / "k8s"
GPU = K8S / "gpu"
DOCS = REPO / "docs" / "deploy.md"
# Applied by hand (docs/deploy.md), never by `kubectl apply -k`: the placeholder key must not be
# installed, and the loader is a one-off.
EXAMPLES = {K8S / "secret.example.yaml", K8S / "model-loader.yaml"}
# The oldest Kubernetes these manifests are meant for and the newest kubernetes-validate 1.37.0
# ships schemas of; both must be in the package (it would otherwise fall back to an older set).
K8S_VERSIONS = ("1.30.0", "1.37.0")
LABEL = ("app.kubernetes.io/name", "yolo3d")
KUSTOMIZATION_FIELDS = {"apiVersion", "kind", "resources", "images", "patches"}
# The strategic-merge keys of the lists a patch may merge (the Kubernetes API's patchMergeKey);
# any other list in a patch replaces the base's, as it does in kustomize.
MERGE_KEYS = {"containers": "name", "initContainers": "name", "env": "name", "volumes": "name",
              "volumeMounts": "mountPath", "ports": "containerPort"}


@pytest.fixture(autouse=True)
def _tools():
    if MISSING:
        pytest.fail(MISSING)


# ---- reading and building -----------------------------------------------------------------------

def load(path: Path) -> list[dict]:
    docs = [d for d in yaml.safe_load_all(path.read_text()) if d is not None]
    assert docs, f"{path.relative_to(REPO)} holds no YAML document"
    assert all(isinstance(d, dict) for d in docs), f"{path}: every document must be a mapping"
    return docs


def yaml_files() -> list[Path]:
    return sorted(p for p in K8S.rglob("*") if p.is_file() and p.suffix in (".yaml", ".yml"))


def image_name(image: str) -> str:
    """'registry:5000/yolo3d:gpu' -> 'registry:5000/yolo3d' (the part kustomize's images match)."""
    image = image.split("@", 1)[0]
    head, sep, tail = image.rpartition(":")
    return head if sep and "/" not in tail else image


def merge(base, patch):
    """A strategic merge patch, as kustomize applies the ones here: maps merge key by key (None
    deletes), lists with a merge key merge item by item (the patch's new items first, where
    kustomize puts them), other lists and scalars are replaced."""
    if not isinstance(base, dict) or not isinstance(patch, dict):
        return copy.deepcopy(patch)
    out = copy.deepcopy(base)
    for key, value in patch.items():
        assert not str(key).startswith("$"), f"patch directive {key}: not modelled by this test"
        if value is None:
            out.pop(key, None)
        elif isinstance(value, list) and key in MERGE_KEYS and isinstance(out.get(key), list):
            k = MERGE_KEYS[key]
            patched = {item[k]: item for item in value}
            old = [merge(item, patched[item[k]]) if item[k] in patched else item
                   for item in out[key]]
            have = {item[k] for item in out[key]}
            out[key] = [copy.deepcopy(item) for item in value if item[k] not in have] + old
        elif isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def pod_specs(doc: dict) -> list[dict]:
    if doc["kind"] == "Pod":
        return [doc["spec"]]
    if doc["kind"] in ("Deployment", "StatefulSet", "DaemonSet", "Job"):
        return [doc["spec"]["template"]["spec"]]
    return []


def containers(doc: dict) -> list[dict]:
    return [c for spec in pod_specs(doc)
            for c in spec.get("initContainers", []) + spec["containers"]]


def build(folder: Path) -> list[dict]:
    """`kustomize build folder` for the fields these kustomizations use; anything else fails
    (so that a new field cannot be silently ignored here: extend this model with it)."""
    k = yaml.safe_load((folder / "kustomization.yaml").read_text())
    assert set(k) <= KUSTOMIZATION_FIELDS, (
        f"{folder}/kustomization.yaml uses {sorted(set(k) - KUSTOMIZATION_FIELDS)}, which "
        f"tests/test_k8s.py's model of kustomize does not know: extend build()")
    assert (k["apiVersion"], k["kind"]) == ("kustomize.config.k8s.io/v1beta1", "Kustomization")
    docs: list[dict] = []
    for entry in k.get("resources", []):
        path = (folder / entry).resolve()
        assert path.exists(), f"{folder}/kustomization.yaml: resource {entry} does not exist"
        docs += build(path) if path.is_dir() else load(path)
    for entry in k.get("patches", []):
        assert set(entry) == {"path"}, f"{folder}: only `- path: FILE` patches are modelled"
        (patch,) = load(folder / entry["path"])
        ident = (patch["apiVersion"], patch["kind"], patch["metadata"]["name"])
        hits = [i for i, d in enumerate(docs)
                if (d["apiVersion"], d["kind"], d["metadata"]["name"]) == ident]
        assert len(hits) == 1, f"{entry['path']}: patches {ident}, found {len(hits)} such objects"
        docs[hits[0]] = merge(docs[hits[0]], patch)
    for image in k.get("images", []):
        assert set(image) <= {"name", "newName", "newTag"}, image
        for doc in docs:
            for c in containers(doc):
                if image_name(c["image"]) == image["name"]:
                    name = image.get("newName", image["name"])
                    tag = image.get("newTag", c["image"][len(image_name(c["image"])) + 1:])
                    c["image"] = f"{name}:{tag}" if tag else name
    return docs


def one(docs: list[dict], kind: str) -> dict:
    found = [d for d in docs if d["kind"] == kind]
    assert len(found) == 1, f"expected one {kind}, found {len(found)}"
    return found[0]


def env_of(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container.get("env", [])}


def quantity(value) -> float:
    """A Kubernetes quantity ('2', '500m', '512Mi', '2Gi') -> a number (cores, bytes)."""
    m = re.fullmatch(r"([0-9.]+)(m|k|M|G|T|Ki|Mi|Gi|Ti)?", str(value))
    assert m, f"quantity {value!r}"
    scale = {None: 1, "m": 1e-3, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12,
             "Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40}[m[2]]
    return float(m[1]) * scale


def port_of(container: dict, port) -> int:
    """A probe's or targetPort's port (a name or a number) -> the container's port number."""
    if isinstance(port, int):
        assert port in [p["containerPort"] for p in container["ports"]], port
        return port
    (found,) = [p["containerPort"] for p in container["ports"] if p.get("name") == port]
    return found


def settings_fields() -> dict[str, str]:
    """YOLO3D_* name -> Settings field, as pydantic-settings reads the environment."""
    from yolo3d.server.settings import Settings

    prefix = Settings.model_config["env_prefix"]
    return {f"{prefix}{name.upper()}": name for name in Settings.model_fields}


VARIANTS = ("cpu", "gpu")


@functools.cache
def built() -> dict[str, list[dict]]:
    """Both variants, built once (in a test, not at import: a broken manifest fails the tests
    here instead of stopping the whole suite's collection)."""
    return {"cpu": build(K8S), "gpu": build(GPU)}


def server(variant: str) -> tuple[dict, dict]:
    """The variant's Deployment and its yolo3d container."""
    deployment = one(built()[variant], "Deployment")
    (container,) = [c for c in containers(deployment) if c["name"] == "yolo3d"]
    return deployment, container


def example(kind: str) -> dict:
    return one([d for path in sorted(EXAMPLES) for d in load(path)], kind)


# ---- files, lint, schemas ------------------------------------------------------------------------

def test_every_file_parses_and_passes_yamllint():
    config = YamlLintConfig(file=str(K8S / ".yamllint"))
    files = yaml_files() + [K8S / ".yamllint"]
    problems = []
    for path in files:
        load(path)
        text = path.read_text()
        problems += [f"{path.relative_to(REPO)}:{p.line}:{p.column}: {p.level}: {p.message}"
                     for p in yamllint_linter.run(text, config, str(path))]
    assert not problems, "yamllint:\n" + "\n".join(problems)


@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_every_object_validates_strictly_against_the_kubernetes_schemas(version):
    shipped = {v.rsplit(".", 1)[0] for v in kubernetes_validate_utils.all_versions()}
    assert version.rsplit(".", 1)[0] in shipped, (
        f"kubernetes-validate {kubernetes_validate.__version__} ships no schemas of Kubernetes "
        f"{version} (it has {sorted(shipped)}): update K8S_VERSIONS and docs/deploy.md")
    objects = built()["cpu"] + built()["gpu"] + [d for p in sorted(EXAMPLES) for d in load(p)]
    failures = []
    for doc in objects:
        name = f"{doc.get('kind')}/{doc.get('metadata', {}).get('name')}"
        try:
            kubernetes_validate.validate(doc, version, strict=True)
        except kubernetes_validate.ValidationError as e:
            where = ".".join(str(p) for p in e.path)
            failures.append(f"{name}: {where}: {e.message}")
        except kubernetes_validate.SchemaNotFoundError as e:
            failures.append(f"{name}: {e.message}")
    assert not failures, f"against Kubernetes {version}:\n" + "\n".join(failures)
    assert {d["kind"] for d in built()["cpu"]} == {
        "Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget",
        "PersistentVolumeClaim"}
    # strict means strict: a misspelt field is refused, not ignored
    typo = copy.deepcopy(server("cpu")[0])
    typo["spec"]["template"]["spec"]["containers"][0]["readinesProbe"] = {}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(typo, version, strict=True)


def test_the_kustomizations_list_every_manifest():
    kustomizations = sorted(K8S.rglob("kustomization.yaml"))
    assert set(kustomizations) == {K8S / "kustomization.yaml", K8S / "base" / "kustomization.yaml",
                                   GPU / "kustomization.yaml"}
    listed = set()
    for path in kustomizations:
        k = yaml.safe_load(path.read_text())
        for entry in k.get("resources", []) + [p["path"] for p in k.get("patches", [])]:
            target = (path.parent / entry).resolve()
            assert target.exists(), f"{path.relative_to(REPO)} lists {entry}, which is missing"
            listed.add(target / "kustomization.yaml" if target.is_dir() else target)
    unlisted = set(yaml_files()) - listed - set(kustomizations) - EXAMPLES
    assert not unlisted, f"manifests no kustomization lists: {sorted(map(str, unlisted))}"
    assert not EXAMPLES & listed, "the examples are applied by hand, never by `kubectl apply -k`"
    # the CPU and the GPU variant are the one base
    assert yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"] == ["base"]
    assert yaml.safe_load((GPU / "kustomization.yaml").read_text())["resources"] == ["../base"]
    # the GPU patch changes what it says and nothing the images transformer owns
    (patch,) = load(GPU / "deployment-gpu.yaml")
    assert all("image" not in c for c in patch["spec"]["template"]["spec"]["containers"])
    cpu, gpu = built()["cpu"], built()["gpu"]
    assert [(d["kind"], d["metadata"]["name"]) for d in cpu] == [
        (d["kind"], d["metadata"]["name"]) for d in gpu]
    assert [d for d in cpu if d["kind"] != "Deployment"] == [
        d for d in gpu if d["kind"] != "Deployment"]


def test_labels_and_selectors_agree():
    for doc in built()["cpu"] + built()["gpu"] + [d for p in sorted(EXAMPLES) for d in load(p)]:
        labels = doc["metadata"].get("labels", {})
        assert labels.get(LABEL[0]) == LABEL[1], f"{doc['kind']}: labels {labels}"
    for variant in VARIANTS:
        deployment, _ = server(variant)
        pod_labels = deployment["spec"]["template"]["metadata"]["labels"]
        selectors = {
            "Deployment": deployment["spec"]["selector"]["matchLabels"],
            "Service": one(built()[variant], "Service")["spec"]["selector"],
            "PodDisruptionBudget":
                one(built()[variant], "PodDisruptionBudget")["spec"]["selector"]["matchLabels"],
            "topologySpreadConstraints": deployment["spec"]["template"]["spec"][
                "topologySpreadConstraints"][0]["labelSelector"]["matchLabels"]}
        for what, selector in selectors.items():
            assert selector and selector.items() <= pod_labels.items(), (what, selector)
            assert selector[LABEL[0]] == LABEL[1]
            # the loader pod shares the name label but must never receive traffic
            loader = example("Pod")["metadata"]["labels"]
            assert not selector.items() <= loader.items(), f"{what} selects the loader pod"


# ---- against the image and the code --------------------------------------------------------------

def test_ports_agree_with_the_image_the_service_and_the_settings():
    from yolo3d.server.settings import Settings

    for variant, target in (("cpu", "cpu"), ("gpu", "gpu")):
        image_port = int(stage_env(STAGE[target])["YOLO3D_PORT"])
        assert STAGE[target].one("EXPOSE").args.split() == [str(image_port)]
        deployment, container = server(variant)
        (port,) = container["ports"]
        assert port["containerPort"] == image_port and port.get("protocol", "TCP") == "TCP"
        env = env_of(container)
        assert Settings(port=env["YOLO3D_PORT"]["value"]).port == image_port
        assert env["YOLO3D_HOST"]["value"] == stage_env(STAGE[target])["YOLO3D_HOST"] == "0.0.0.0"
        service = one(built()[variant], "Service")
        assert service["spec"]["type"] == "ClusterIP"
        (sport,) = service["spec"]["ports"]
        assert sport["port"] == 80
        assert port_of(container, sport["targetPort"]) == image_port
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            assert port_of(container, container[probe]["httpGet"]["port"]) == image_port
        annotations = deployment["spec"]["template"]["metadata"]["annotations"]
        assert int(annotations["prometheus.io/port"]) == image_port


def test_the_probes_and_the_scrape_path_are_routes_of_the_app():
    import asyncio

    import httpx

    from yolo3d.server.app import create_app
    from yolo3d.server.settings import Settings

    # No model: create_app loads one only in its lifespan, which the ASGI transport does not
    # run, so this is the app of a pod whose model is still loading. A key is set.
    app = create_app(Settings(api_key="a-key"))
    routes = {(method.upper(), path) for path, ops in app.openapi()["paths"].items()
              for method in ops}
    wanted = set()
    for variant in VARIANTS:
        deployment, container = server(variant)
        paths = {probe: container[probe]["httpGet"]["path"]
                 for probe in ("startupProbe", "readinessProbe", "livenessProbe")}
        assert paths == {"startupProbe": "/healthz", "readinessProbe": "/readyz",
                         "livenessProbe": "/healthz"}
        scrape = deployment["spec"]["template"]["metadata"]["annotations"]["prometheus.io/path"]
        for path in [*paths.values(), scrape]:
            assert ("GET", path) in routes, f"{path} is not a GET route of the app"
            wanted.add(path)
        for probe in paths:
            assert container[probe]["httpGet"].get("scheme", "HTTP") == "HTTP"
            assert "httpHeaders" not in container[probe]["httpGet"]
        # the start-up window covers a slow load; liveness waits for it (startupProbe)
        startup = container["startupProbe"]
        assert startup["periodSeconds"] * startup["failureThreshold"] >= 120
        assert "initialDelaySeconds" not in container["livenessProbe"]
    assert wanted == {"/healthz", "/readyz", "/metrics"}

    async def ask() -> dict[str, httpx.Response]:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://pod") as client:
            return {path: await client.get(path) for path in ("/healthz", "/readyz", "/metrics",
                                                               "/v1/model")}

    answers = asyncio.run(ask())
    # open to the probes although a key is set; ready only once the model is loaded
    assert answers["/healthz"].status_code == 200
    assert answers["/healthz"].json() == {"status": "ok"}
    assert answers["/readyz"].status_code == 503
    assert answers["/readyz"].json() == {"detail": "loading the model"}
    assert answers["/metrics"].status_code == 200
    assert answers["/v1/model"].status_code == 401


def test_every_variable_is_a_setting_and_valid():
    from yolo3d.server.settings import Settings

    fields = settings_fields()
    for variant in VARIANTS:
        deployment, container = server(variant)
        for c in containers(deployment):
            assert "envFrom" not in c, "envFrom hides the names: list each variable"
            for name in env_of(c):
                assert name in fields, f"{name} is not a setting of server/settings.py"
        env = env_of(container)
        values = {fields[n]: (e["value"] if "value" in e else "from-a-secret")
                  for n, e in env.items()}
        settings = Settings(**values)  # the settings' own validation, e.g. a provider's name
        assert settings.workers == 1  # the port opens only after the model is loaded
        assert (settings.provider == "cuda") == (variant == "gpu")
        assert settings.api_key is not None and "value" not in env["YOLO3D_API_KEY"]


def test_service_links_cannot_shadow_the_settings():
    fields = settings_fields()
    for service in {d["metadata"]["name"] for d in built()["cpu"] if d["kind"] == "Service"}:
        prefix = service.upper().replace("-", "_")
        link_vars = {f"{prefix}_SERVICE_HOST", f"{prefix}_SERVICE_PORT", f"{prefix}_PORT"}
        # the Service named yolo3d would set YOLO3D_PORT=tcp://IP:80 in every pod
        assert link_vars & set(fields) == {"YOLO3D_PORT"}
    for doc in [server(v)[0] for v in VARIANTS] + [example("Pod")]:
        for spec in pod_specs(doc):
            assert spec["enableServiceLinks"] is False
            assert spec["automountServiceAccountToken"] is False


def test_pods_run_as_the_image_user_non_root_and_read_only():
    # the loader runs the CPU image
    for doc, target in [(server("cpu")[0], "cpu"), (server("gpu")[0], "gpu"),
                        (example("Pod"), "cpu")]:
        uid, gid = (int(x) for x in STAGE[target].one("USER").args.split(":"))
        assert uid != 0 and gid != 0
        (spec,) = pod_specs(doc)
        pod = spec["securityContext"]
        assert pod["runAsNonRoot"] is True
        assert (pod["runAsUser"], pod["runAsGroup"]) == (uid, gid)
        assert pod["seccompProfile"] == {"type": "RuntimeDefault"}
        assert not spec.get("hostNetwork") and not spec.get("hostPID")
        assert all("hostPath" not in v for v in spec.get("volumes", []))
        for c in spec["containers"]:
            sc = c["securityContext"]
            assert sc["allowPrivilegeEscalation"] is False
            assert sc["readOnlyRootFilesystem"] is True
            assert sc["runAsNonRoot"] is True
            assert sc["capabilities"] == {"drop": ["ALL"]}
            assert not sc.get("privileged")
            assert "runAsUser" not in sc or sc["runAsUser"] == uid
    # the one place the service writes (multipart spooling, binary PLY) is a scratch volume
    for variant in VARIANTS:
        deployment, container = server(variant)
        volumes = {v["name"]: v for v in deployment["spec"]["template"]["spec"]["volumes"]}
        (tmp,) = [m for m in container["volumeMounts"] if m["mountPath"] == "/tmp"]
        assert "emptyDir" in volumes[tmp["name"]] and not tmp.get("readOnly")


def test_the_api_key_comes_from_the_secret_the_docs_create():
    secret = example("Secret")
    keys = set(secret.get("stringData", {})) | set(secret.get("data", {}))
    for variant in VARIANTS:
        ref = env_of(server(variant)[1])["YOLO3D_API_KEY"]["valueFrom"]["secretKeyRef"]
        assert ref["name"] == secret["metadata"]["name"]
        assert ref["key"] in keys
        assert not ref.get("optional"), "a missing Secret must stop the pod, not drop the key"
    created = re.findall(r"kubectl create secret generic (\S+)[^\n]*--from-literal=([\w.-]+)=",
                         DOCS.read_text())
    assert created and set(created) == {(ref["name"], ref["key"])}, created
    assert "YOLO3D_API_KEY" in DOCS.read_text()


def test_the_bundle_is_on_the_read_only_model_volume():
    claims = {d["metadata"]["name"]: d for d in built()["cpu"]
              if d["kind"] == "PersistentVolumeClaim"}
    (claim,) = claims.values()
    # pods of one Deployment on several nodes, at once
    assert "ReadWriteMany" in claim["spec"]["accessModes"]
    for variant in VARIANTS:
        deployment, container = server(variant)
        volumes = {v["name"]: v for v in deployment["spec"]["template"]["spec"]["volumes"]}
        model = Path(env_of(container)["YOLO3D_MODEL"]["value"])
        mounts = [m for m in container["volumeMounts"] if model.is_relative_to(m["mountPath"])]
        assert len(mounts) == 1, f"YOLO3D_MODEL={model} is on {len(mounts)} mounts"
        (mount,) = mounts
        assert model != Path(mount["mountPath"]), "the bundle is a folder on the volume"
        assert mount["readOnly"] is True and "subPath" not in mount
        pvc = volumes[mount["name"]]["persistentVolumeClaim"]
        assert pvc["claimName"] in claims and pvc["readOnly"] is True
    # the loader writes the same claim at the same place
    loader = example("Pod")
    (lmount,) = loader["spec"]["containers"][0]["volumeMounts"]
    (lvol,) = loader["spec"]["volumes"]
    assert lvol["persistentVolumeClaim"]["claimName"] == claim["metadata"]["name"]
    assert lmount["mountPath"] == mount["mountPath"] and not lmount.get("readOnly")
    assert f"{model}" in DOCS.read_text()


def measured_rss_mb() -> float:
    """The largest 'RSS max MB' of docs/RELIABILITY.md's load runs (the measured service)."""
    lines = (REPO / "docs" / "RELIABILITY.md").read_text().splitlines()
    found = []
    for i, line in enumerate(lines):
        if line.startswith("| RSS start MB"):
            header = [c.strip() for c in line.strip("|").split("|")]
            row = [c.strip() for c in lines[i + 2].strip("|").split("|")]
            found.append(float(row[header.index("RSS max MB")]))
    assert found, "docs/RELIABILITY.md has no 'RSS max MB' table: where is the measured RSS?"
    return max(found)


def test_resources_fit_the_measured_service():
    from yolo3d.server.settings import Settings

    fields = settings_fields()
    rss = measured_rss_mb() * 1e6
    for variant in VARIANTS:
        deployment, container = server(variant)
        env = env_of(container)
        settings = Settings(**{fields[n]: e["value"] for n, e in env.items() if "value" in e})
        requests, limits = container["resources"]["requests"], container["resources"]["limits"]
        for what in ("cpu", "memory"):
            assert quantity(requests[what]) <= quantity(limits[what]), what
        # onnxruntime's threads, per worker, within the CPU the pod may use
        assert settings.threads is not None, "unset, onnxruntime takes every core of the node"
        assert settings.threads * settings.workers <= quantity(limits["cpu"])
        # the measured RSS with room, and the admitted uploads on top (each body is buffered
        # whole, twice while its chunks are joined)
        admitted = settings.max_concurrent + settings.max_queue
        assert quantity(requests["memory"]) >= 1.5 * rss
        assert quantity(limits["memory"]) >= rss + admitted * 2 * settings.max_body_bytes
        volumes = {v["name"]: v for v in deployment["spec"]["template"]["spec"]["volumes"]}
        tmp = volumes["tmp"]["emptyDir"]
        assert quantity(tmp["sizeLimit"]) >= admitted * settings.max_body_bytes
        assert tmp.get("medium") != "Memory", "a memory-backed /tmp counts against the limit"
    _, cpu = server("cpu")
    assert env_of(cpu)["YOLO3D_THREADS"]["value"] == cpu["resources"]["limits"]["cpu"]
    assert quantity(cpu["resources"]["requests"]["cpu"]) == int(
        env_of(cpu)["YOLO3D_THREADS"]["value"])


def test_the_gpu_variant():
    deployment, container = server("gpu")
    spec = deployment["spec"]["template"]["spec"]
    assert container["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert spec["nodeSelector"] == {"nvidia.com/gpu.present": "true"}
    assert {"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"} in spec[
        "tolerations"]
    assert env_of(container)["YOLO3D_PROVIDER"]["value"] == "cuda"
    # the tag the Dockerfile's gpu target is built as, and nothing else of the CPU one changed
    assert "gpu" in STAGE and "docker build --target gpu -t yolo3d:gpu ." in (
        REPO / "Dockerfile").read_text()
    assert container["image"] == "yolo3d:gpu"
    _, cpu = server("cpu")
    assert cpu["image"] == "yolo3d:latest"  # `docker build -t yolo3d .`, the cpu target
    assert "nvidia.com/gpu" not in cpu["resources"]["limits"]
    assert "YOLO3D_PROVIDER" not in env_of(cpu)  # auto: OpenVINO on x86_64, the CPU EP on arm64
    same = {k: v for k, v in cpu.items() if k not in ("image", "env", "resources", "startupProbe")}
    assert same == {k: v for k, v in container.items() if k in same}
    assert env_of(container) == {**env_of(cpu), "YOLO3D_PROVIDER": env_of(container)[
        "YOLO3D_PROVIDER"]}


def test_the_autoscaler_and_the_disruption_budget():
    for variant in VARIANTS:
        deployment, container = server(variant)
        hpa = one(built()[variant], "HorizontalPodAutoscaler")
        assert hpa["apiVersion"] == "autoscaling/v2"
        assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": deployment["apiVersion"],
                                                 "kind": "Deployment",
                                                 "name": deployment["metadata"]["name"]}
        (metric,) = hpa["spec"]["metrics"]
        assert metric["type"] == "Resource" and metric["resource"]["name"] == "cpu"
        assert metric["resource"]["target"]["type"] == "Utilization"
        # utilisation is of the request: every container must have one
        assert all("cpu" in c["resources"]["requests"] for c in containers(deployment))
        # the HPA owns the count; an applied `replicas` would reset it on every apply
        assert "replicas" not in deployment["spec"]
        pdb = one(built()[variant], "PodDisruptionBudget")
        assert hpa["spec"]["minReplicas"] > pdb["spec"]["minAvailable"], (
            "the budget would forbid every voluntary eviction at the minimum")
        assert hpa["spec"]["maxReplicas"] >= hpa["spec"]["minReplicas"]
        rolling = deployment["spec"]["strategy"]["rollingUpdate"]
        assert rolling["maxUnavailable"] == 0 and rolling["maxSurge"] >= 1


def test_the_grace_period_covers_the_drain():
    # uvicorn drains the requests in flight for this long after SIGTERM (server/serve.py)
    (drain,) = re.findall(r"timeout_graceful_shutdown=(\d+)",
                          (REPO / "server" / "serve.py").read_text())
    for variant in VARIANTS:
        deployment, container = server(variant)
        sleep = container["lifecycle"]["preStop"]["exec"]["command"]
        assert sleep[0] == "sleep"
        grace = deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
        assert grace >= int(sleep[1]) + int(drain) + 5


def test_the_docs_name_the_commands_and_files():
    text = DOCS.read_text()
    for command in ("kubectl apply -k deploy/k8s", "kubectl apply -k deploy/k8s/gpu",
                    "kubectl apply -f deploy/k8s/model-loader.yaml", "kubectl cp",
                    "tests/test_k8s.py"):
        assert command in text, command
    for path in [p.relative_to(REPO) for p in yaml_files()]:
        assert path.name in text, f"docs/deploy.md does not mention {path}"
