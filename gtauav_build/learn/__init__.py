"""Learning: the weighted-InfoNCE loss, mutually exclusive sampling, encoder, training loop."""

# images embedded at once by eval, localize, index and locate: the embeddings are bitwise those of batches of 16
# and 64 (EfficientNet-Lite0 at 96, 128, 224 and 384 px on the CPU; not of batches of 1), no slower on the CPU,
# while 64 held 130 MB more and 16 about 25 MB more (SIFT's localize on 180 full-size photos: 998-1,007 MB at 16)
EMBED_BATCH = 8
MAX_IMG_SIZE = 2048  # pixels a side: --img-size's bound, and any input size a file asks for (a batch of 32: 1.6 GB)
