"""hierloc_export: offline tooling (torch, onnx) that trains and exports the retrieval student."""
