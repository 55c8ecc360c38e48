"""cluster.yaml passes Ray's own cluster-launcher validation and keeps work off the head."""

from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cluster():
    return yaml.safe_load((ROOT / "cluster.yaml").read_text())


def test_cluster_yaml_passes_ray_validation(cluster):
    from ray.autoscaler._private.util import prepare_config, validate_config

    prepared = prepare_config(cluster)
    validate_config(prepared)
    assert prepared["head_node_type"] == "head"


def test_head_has_no_cpus_and_there_are_cpu_and_gpu_workers(cluster):
    types = cluster["available_node_types"]
    assert types[cluster["head_node_type"]]["resources"] == {"CPU": 0}
    assert {"cpu_worker", "gpu_worker"} <= set(types)
    assert any("pip install" in c and "qgmg" in c for c in cluster["setup_commands"])


def test_a_broken_cluster_yaml_is_rejected(cluster):
    import jsonschema
    from ray.autoscaler._private.util import prepare_config, validate_config

    broken = dict(cluster, head_node_type="nope")
    with pytest.raises((ValueError, jsonschema.ValidationError)):
        validate_config(prepare_config(broken))


def test_the_job_server_listens_on_the_heads_loopback_only(cluster):
    """The dashboard runs whatever it is sent: it is reached through `ray dashboard`'s tunnel."""
    (start,) = [c for c in cluster["head_start_ray_commands"] if "ray start --head" in c]
    assert "--dashboard-host=127.0.0.1" in start
    commands = cluster["head_start_ray_commands"] + cluster["worker_start_ray_commands"]
    assert not any("0.0.0.0" in c for c in commands)


def test_token_auth_is_on_and_nothing_switches_it_off(cluster):
    assert cluster["auth_mode"] == "token"
    every = [
        *cluster["setup_commands"],
        *cluster["head_start_ray_commands"],
        *cluster["worker_start_ray_commands"],
        *cluster["head_setup_commands"],
        *cluster["worker_setup_commands"],
    ]
    assert not any("RAY_AUTH_MODE" in c for c in every)


def test_every_node_type_names_one_explicit_security_group(cluster):
    """With SecurityGroupIds on every node type the launcher creates no group of its own (its
    default admits SSH from 0.0.0.0/0): the group of docs/cluster.md admits SSH from one CIDR
    and traffic between its members only."""
    groups = {
        name: node["node_config"].get("SecurityGroupIds")
        for name, node in cluster["available_node_types"].items()
    }
    assert all(groups.values()), f"node types without SecurityGroupIds: {groups}"
    assert len({tuple(g) for g in groups.values()}) == 1, groups
    assert "security_group" not in cluster["provider"]  # its rules only add to the defaults
