"""Inference: rankers and aggregators of candidate poses, estimators and checkpoint loading."""

#: The ranker and aggregator of every estimate unless told otherwise (the configs' ``ranker``
#: and ``aggregator`` groups say the same, checked by the tests): rank by the best score the
#: model has (its critic, else the box fit of its size head) and average the densest mode of
#: the kept candidates (``docs/results.md``, "The bundled model v3", has the measurements).
DEFAULT_RANKER = "auto"
DEFAULT_AGGREGATOR = "mode"
