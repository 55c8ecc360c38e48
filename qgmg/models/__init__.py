"""Learned models: the Encode-Process-Decode core and the GNN dynamics model built on it."""
