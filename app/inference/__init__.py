"""The model side: the ONNX engines and their calibration, the batching queues and the thread
they run on, the tensors of the Open Inference Protocol, and the :class:`Predictor` that owns
them."""
