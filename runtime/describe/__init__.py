"""Images to descriptors: the model's manifest, ONNX sessions, shared weights, whitening, conditions."""
