"""``bellowpair sweep``: robustness and tuning studies over many points, on Dask.

``spec`` reads the sweep spec (the one reader), ``sampling`` places the points (grid or a
seeded Latin hypercube), ``points`` runs a chunk of points (the compiled closed loop and the
tuning tool's verdict), ``engine`` runs the chunks on Dask (embedded, or a ``distributed``
scheduler) into a resumable Parquet dataset, ``report`` draws and summarises it.
"""
