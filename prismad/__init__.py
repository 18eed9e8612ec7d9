"""PrismAD: a Semantic Mixture-of-Planners for end-to-end autonomous driving."""

__version__ = "0.1.0"
