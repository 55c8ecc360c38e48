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
