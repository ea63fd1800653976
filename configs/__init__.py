"""The Hydra config tree of rfmpose, shipped inside the package as ``rfmpose.configs``."""
