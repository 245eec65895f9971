"""mpmlctl: a nominal NMPC with a learned compensation for model-plant mismatch (CAL, MPML)."""

__version__ = "0.1.0"
