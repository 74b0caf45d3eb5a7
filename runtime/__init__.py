"""nightloc runtime: torch-free data model, readers, ONNX descriptor sessions, HNSW index, localization."""
