"""phasematch: cross-morphology motion matching on a learned phase manifold."""

__version__ = "0.1.0"
