"""Networks of RFM-Pose: point-cloud encoders (registered under ``encoder``) and the velocity
network Γθ(x_t, t | O) of the flow.

Importing this package is cheap; :mod:`rfmpose.models.encoders` and
:mod:`rfmpose.models.velocity` import torch.
"""
