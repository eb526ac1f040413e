"""Embedding images with a model: where the model comes from (source.py), embedding here or on an executor
(embed.py), and the shards an executor writes and a rerun resumes (shards.py). eval, localize, index,
locate and track embed through this room only."""
