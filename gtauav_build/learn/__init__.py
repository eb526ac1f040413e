"""Learning: the weighted-InfoNCE loss, mutually exclusive sampling, encoder, training loop."""

# images embedded at once by eval, localize, index and locate: the embeddings are bitwise those of batches of 64
# (EfficientNet-Lite0 at 384 px on the CPU) while the activations of 64 held 130 MB more
EMBED_BATCH = 16
MAX_IMG_SIZE = 2048  # pixels a side: --img-size's bound, and any input size a file asks for (a batch of 32: 1.6 GB)
