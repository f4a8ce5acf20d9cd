"""Runnable examples: ``python -m amf_selector.examples.synthetic --instance NAME``."""
