"""mosaic: chains the pairwise transforms, composites frames onto a growing canvas, writes the outputs."""
