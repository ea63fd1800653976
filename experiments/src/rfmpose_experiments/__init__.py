"""rfmpose's research plugin: stage-2 strategies measured in ``experiments/findings`` that did
not make the product. rfmpose itself never imports this package."""
