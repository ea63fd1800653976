site_name: rfmpose
site_description: Fast category-level 6D object pose estimation and tracking with RFM-Pose
repo_name: rfmpose
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Concepts: concepts.md
  - Data: data.md
  - Training: training.md
  - Evaluation: evaluation.md
  - Tracking: tracking.md
  - Viewer: viewer.md
  - Reliability: reliability.md
  - Python API and predict: api.md
  - Deployment: deployment.md
  - Results: results.md
  - Changelog: changelog.md
  - Writing a plugin: plugins.md
  - Configuration: configuration.md
  - Components: components.md
  - Developer contracts: developer/contracts.md
  - API reference: reference/
plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_pages.py
  - literate-nav:
      nav_file: SUMMARY.md
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
