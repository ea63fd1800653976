"""Deployment formats of a trained model's networks (``rfmpose export``, docs/deployment.md).

:mod:`rfmpose.export.onnx` writes the encoder, the velocity field and the critic as ONNX graphs
with a JSON of the settings that run them, and runs them with onnxruntime as a backend of the
sampler (:class:`~rfmpose.export.onnx.OnnxNetworks`); :mod:`rfmpose.export.torchscript` writes the
same graphs as TorchScript. Neither is imported by ``import rfmpose``; onnxruntime is imported
only when an ONNX graph is run.
"""
