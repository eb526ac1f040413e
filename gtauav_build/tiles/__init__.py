"""The tile grid (pure arithmetic) and the pyramid writer."""
