"""Hydra configs of the example plugin, added to rfmpose's search path."""
