"""The capture simulator: raw recordings in the real formats plus their hidden ground truth.

It may use body/, sensors/, geometry/, io/ and render/; no pipeline code imports it.
"""
