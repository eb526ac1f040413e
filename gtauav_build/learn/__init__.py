"""Learning: the weighted-InfoNCE loss, mutually exclusive sampling, encoder, training loop."""

MAX_IMG_SIZE = 2048  # pixels a side: --img-size's bound, and any input size a file asks for (a batch of 32: 1.6 GB)
