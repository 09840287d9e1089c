"""Shape estimators: the MC-dropout network, the baselines, the model-based method, ONNX."""
