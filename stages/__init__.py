"""The pipeline's stages: each a pure algorithm core plus a thin adapter (``stage.py``) for the runner."""
