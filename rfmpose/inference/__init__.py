"""Inference: rankers and aggregators of candidate poses, estimators and checkpoint loading."""

#: The ranker, keep ratio ρ and aggregator of every estimate unless told otherwise (the configs'
#: ``ranker`` and ``aggregator`` groups and ``sampling.keep_ratio`` say the same, checked by the
#: tests): rank by the best score the model has (its scorer, its critic, else the box fit of its
#: size head), keep the top 30 % and average the densest mode of the kept candidates
#: (``docs/changelog.md``, v3 and v5, says when and why; the paper's ρ is 0.6).
DEFAULT_RANKER = "auto"
DEFAULT_KEEP_RATIO = 0.3
DEFAULT_AGGREGATOR = "mode"
