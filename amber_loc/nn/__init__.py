"""Neural-network modules of the AnyAmber tracker (range filter, ...)."""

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
