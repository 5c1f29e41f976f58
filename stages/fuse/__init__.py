"""fuse: improves the clarity of each frame from its registered neighbours."""
