"""Neural-network modules of the AnyAmber tracker: range filter (+ streaming), heterogeneous
EGAT, Sinkhorn and the bearing matching network."""

from .egat import (
    EDGE_DIMS,
    NODE_DIMS,
    EdgeGATConv,
    EGATConfig,
    HeteroEGAT,
    HeteroEGATLayer,
    batch_graphs,
    graph_from_problem,
    relation_key,
    segment_softmax,
)
from .range_filter import DEFAULT_LAMBDA_D, RangeFilter, RangeFilterConfig, range_nll

__all__ = ["DEFAULT_LAMBDA_D", "RangeFilter", "RangeFilterConfig", "range_nll"]
__all__ += ["EDGE_DIMS", "NODE_DIMS", "EdgeGATConv", "EGATConfig", "HeteroEGAT",
            "HeteroEGATLayer", "batch_graphs", "graph_from_problem", "relation_key",
            "segment_softmax"]

from .matching import MatchingConfig, MatchingNetwork  # noqa: E402
from .range_stream import RangeStream, filter_sequence  # noqa: E402
from .sinkhorn import log_optimal_transport, mutual_matches  # noqa: E402

__all__ += ["MatchingConfig", "MatchingNetwork", "RangeStream", "filter_sequence",
            "log_optimal_transport", "mutual_matches"]
