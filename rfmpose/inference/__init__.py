"""Inference: rankers and aggregators of candidate poses, estimators and checkpoint loading."""
