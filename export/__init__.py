"""uppnet_export: torch -> ONNX export of the learned blocks and the model manifest."""
