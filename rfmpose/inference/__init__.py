"""Inference: rankers and aggregators of candidate poses, settings, estimators and checkpoint loading.

Every inference default (K, H, ρ, ranker, aggregator, cloud filter, refinement, backend) lives in
:class:`rfmpose.inference.settings.InferenceSettings`.
"""
