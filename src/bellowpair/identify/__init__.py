"""Identification: fit the rig's model to its own runs (``bellowpair excite``, ``identify``)."""
