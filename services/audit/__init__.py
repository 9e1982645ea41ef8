"""Offline audit of posd's MCAP logs: ``posd inspect``, ``replay``, ``export``, ``plot``.

- :mod:`services.audit.mcap_read`: reading any MCAP with mcap's public reader (files cut
  short by a crash, damaged or hostile files: bounded, reported with byte offsets)
- :mod:`services.audit.inspect`: per-topic counts, rates, gaps, timing, events, estimates
- :mod:`services.audit.replay`: the prefilters and the filter re-run from ``/raw/*``
- :mod:`services.audit.export`: CSV per topic, TUM trajectories
- :mod:`services.audit.plot`: trajectory, heading, biases with 3-sigma, innovations
- :mod:`services.audit.commands`: the ``posd`` subcommands
"""
