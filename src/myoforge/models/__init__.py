"""Compiled kernels of the bundled models, built by the package build.

``myoforge.models.shorten_fast`` etc.; see ``cellml_models/models.toml``.
"""
