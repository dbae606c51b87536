"""uppnet_models: the shipped, trained model as package data (``uppnet-default/``: manifest.json +
the ONNX graphs). ``uppnet_runtime.model_location.default_model_dir`` finds it with
importlib.resources, in a source checkout and in an installed wheel alike. The checkpoint the
graphs were exported from (``uppnet-default.pt``) stays in the repository and is not packaged.
"""
