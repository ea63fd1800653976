"""``rfmpose view``: a local browser viewer of estimates, candidates and tracks (built on viser).

- :mod:`rfmpose.viewer.candidates`: the ``candidates.npz`` file that ``rfmpose eval`` and
  ``rfmpose predict`` write when asked (``eval.save_candidates=true``, ``--candidates``);
- :mod:`rfmpose.viewer.loading`, :mod:`rfmpose.viewer.tracks`, :mod:`rfmpose.viewer.frames`:
  a run folder read into a scene description (NumPy only);
- :mod:`rfmpose.viewer.scene`, :mod:`rfmpose.viewer.modemap`, :mod:`rfmpose.viewer.app`: the
  scene, the panel's mode map and the controls, drawn into a viser server they are given;
- :mod:`rfmpose.viewer.browser`, :mod:`rfmpose.viewer.screenshot`: headless Chromium for
  ``--screenshot`` and the tests;
- :mod:`rfmpose.viewer.command`: the subcommand, the one place that imports viser.

viser is an optional extra (``pip install 'rfmpose[viewer]'``), imported only when ``rfmpose
view`` runs, so neither ``import rfmpose`` nor inference ever loads it.
"""
