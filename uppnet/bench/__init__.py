"""uppnet-bench: the paper's evaluation, classical baselines, latency and scaling."""
