"""``posd fleet``: every robot's logs audited at once on Dask distributed.

- :mod:`services.fleet.scan`: ``posd fleet scan``, one Parquet row per log;
- :mod:`services.fleet.table`: the table on disk (parts, merge, resume);
- :mod:`services.fleet.report`: ``posd fleet report``, estimates over time and drifts;
- :mod:`services.fleet.commands`: the subcommand's wiring into ``services.cli``.

Needs the ``fleet`` extra (``dask[distributed]``, ``pyarrow``); the report's plots the
``plot`` extra (matplotlib).
"""
