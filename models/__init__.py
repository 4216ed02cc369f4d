"""Training side: datasets (synthetic benchmark and real-format loaders) and, later, the network."""
