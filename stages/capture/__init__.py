"""capture: turns a source (image folder, video file, camera, ...) into numbered, stamped frames."""
