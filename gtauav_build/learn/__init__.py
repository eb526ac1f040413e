"""Learning: the weighted-InfoNCE loss, mutually exclusive sampling, encoder, training loop."""
