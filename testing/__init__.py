"""Helpers the tests, the benches and blend_files/make_scenes.py share (not shipped, not tests)."""
