"""BuildGraph(s, ω): vertex choice per resolution, k-NN mesh edges, contact edges, batching."""

from qgmg.graph.build import (
    EDGE_FEATURES,
    Graph,
    GraphBatch,
    GraphBuilder,
    Topology,
    batch_topologies,
    capsule_axis,
    global_feature_size,
    make_graph,
    node_feature_size,
    rest_graph,
)
from qgmg.graph.edges import contact_pairs, knn_connected, knn_edges, n_components
from qgmg.graph.resolution import Resolution, check_omega, farthest_point_sampling, make_resolution

__all__ = [
    "EDGE_FEATURES",
    "Graph",
    "GraphBatch",
    "GraphBuilder",
    "Resolution",
    "Topology",
    "batch_topologies",
    "capsule_axis",
    "global_feature_size",
    "check_omega",
    "contact_pairs",
    "farthest_point_sampling",
    "knn_connected",
    "knn_edges",
    "make_graph",
    "make_resolution",
    "n_components",
    "node_feature_size",
    "rest_graph",
]
