"""The bottom layer: tools, formats and the model's spec shared by every other layer, numpy only (no JAX).

export/ runs onboard without JAX and imports from here; tests/test_layers.py keeps it JAX-free.
"""
