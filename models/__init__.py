"""The training side (PyTorch): the MCOP network (network/), the synthetic benchmark and dataset readers
(data/), losses, training, evaluation and the bundled models (zoo/)."""
