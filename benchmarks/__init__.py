"""The throughput suite (``jaxattn bench``) and its NumPy / pure-Python baselines."""
