"""uppnet: the PyTorch half of UPPNet (model, losses, data, training, reference pipeline)."""

__version__ = "0.1.0"
