"""Anonymous bearing association (paper IV-C): training data, pretraining, the tracker-facing
matchers and the benchmark. See :mod:`amber_loc.nn.matching` for the network itself."""

from .matcher import (
    DEFAULT_CHECKPOINT,
    METHODS,
    HandcraftMatcher,
    Matcher,
    NetworkMatcher,
    TruthMatcher,
    make_matcher,
    parse_method,
)

__all__ = ["DEFAULT_CHECKPOINT", "METHODS", "HandcraftMatcher", "Matcher", "NetworkMatcher",
           "TruthMatcher", "make_matcher", "parse_method"]
