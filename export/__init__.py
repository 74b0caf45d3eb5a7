"""nightloc export: one ONNX graph per condition bin, with GeM, L2 and whitening fused."""
