"""The flapstitch runtime: Zenoh sessions, the stage runner, router, launcher, recorder, replay and CLI.

It moves messages and knows nothing about images.
"""
__version__ = "0.1.0"
