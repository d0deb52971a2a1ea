"""The Ray deploy files (deploy/ray/) as far as this machine can check them: it has no
Kubernetes and no Slurm, so neither runs here (docs/scale-out.md says so). The KubeRay manifest
is read as a RayCluster, the sbatch script is parsed by bash, and every zenrl command line in
either is parsed by zenrl's own CLI, so a renamed flag fails here."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import tomllib
from pathlib import Path

import yaml

from services.cli import build_parser
from services.ray_stack.cluster import HEAD_RESOURCE

REPO = Path(__file__).resolve().parents[1]
RAY_DIR = REPO / "deploy" / "ray"


_SHELL_VALUES = {
    '"$head_ip:$port"': "10.0.0.1:6379",
    '"$ACTORS"': "8",
    '"$EXPERIMENT"': "experiments/cartpole/ppo.toml",
}


def _zenrl_lines(text: str) -> list[list[str]]:
    """Each `zenrl ...` command in ``text`` (comments included), as argv without `zenrl`."""
    found = []
    for line in text.splitlines():
        match = re.search(r"(?:^|#\s*|\s)zenrl (up|train|scale|cluster)\b(.*)$", line)
        if match:
            command = f"{match.group(1)}{match.group(2)}"
            for variable, value in _SHELL_VALUES.items():  # what the script's variables hold
                command = command.replace(variable, value)
            found.append(shlex.split(command))
    return found


def _ray_pin() -> str:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    return str(project["optional-dependencies"]["ray"][0])


def test_the_kuberay_manifest_is_a_raycluster_with_a_pinned_head_and_the_service() -> None:
    documents = list(yaml.safe_load_all((RAY_DIR / "raycluster.yaml").read_text()))
    cluster = next(d for d in documents if d["kind"] == "RayCluster")
    assert cluster["apiVersion"] == "ray.io/v1"
    assert f"ray=={cluster['spec']['rayVersion']}" == _ray_pin()  # the image's Ray
    head = cluster["spec"]["headGroupSpec"]
    # KubeRay passes the value to `ray start --resources=`; it is JSON inside a quoted string.
    resources = json.loads(json.loads(head["rayStartParams"]["resources"]))
    assert resources == {HEAD_RESOURCE: 1}
    ports = {p["containerPort"] for p in head["template"]["spec"]["containers"][0]["ports"]}
    assert {7447, 8642} <= ports
    assert cluster["spec"]["workerGroupSpecs"][0]["replicas"] >= 1
    service = next(d for d in documents if d["kind"] == "Service")
    assert service["spec"]["selector"] == {
        "ray.io/cluster": cluster["metadata"]["name"],
        "ray.io/node-type": "head",
    }
    assert {p["port"] for p in service["spec"]["ports"]} == {7447, 8642}


def test_the_sbatch_script_parses_and_its_zenrl_commands_are_the_cli_s() -> None:
    script = RAY_DIR / "zenrl-slurm.sbatch"
    subprocess.run(["bash", "-n", str(script)], check=True, timeout=30)
    text = script.read_text()
    assert "--resources='{\"zenrl_head\": 1}'" in text  # the head the router is pinned to
    commands = _zenrl_lines(text) + _zenrl_lines((RAY_DIR / "raycluster.yaml").read_text())
    assert {c[0] for c in commands} == {"up", "train", "cluster"}
    parser = build_parser()
    for argv in commands:
        parser.parse_args(argv)  # SystemExit on an unknown flag or a missing value
