"""The HTTP side: the routes (``/predict``, the Open Inference Protocol, the stream, health, the
demo page), who may call them (``auth``), how a request is read (``requests``), how an error is
answered, and what is counted of each request."""
