"""Data: the one pair type (registration.RegistrationPair), its sources (sources/: file formats, real-scan recipes,
the real pool, the demo's samples; simulator/: procedural scenes and scans), the one catalogue ``pairs(spec)``
(catalogue.py), and the Decision PCR dataset (builder.py and the shard format, shards.py)."""

from dpcr_ros.data.catalogue import pairs

__all__ = ["pairs"]
