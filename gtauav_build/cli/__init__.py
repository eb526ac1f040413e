"""The command-line interface: thin click commands over the core functions."""
