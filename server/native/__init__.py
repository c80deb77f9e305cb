"""The compiled core (one CPython extension, ``_native``, built from the C units here)."""
