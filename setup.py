"""Package discovery that pyproject.toml cannot express: the top-level configs/ folder ships
as the ``rfmpose.configs`` package, next to the packages found under rfmpose/."""

from setuptools import find_packages, setup

setup(packages=find_packages(include=["rfmpose", "rfmpose.*"]) + ["rfmpose.configs"])
