"""The package version (also ``rfmpose.__version__``; pyproject.toml states the same)."""

__version__ = "0.1.0"
