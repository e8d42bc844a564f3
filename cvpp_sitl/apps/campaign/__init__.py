"""Campaigns: sweeps of 10^5+ trials over faults, ω0, initial states and winds, on Dask.

``cvpp-sitl campaign SPEC`` (docs/campaign.md). The pieces, in the order a campaign uses them:

- :mod:`.spec`: the TOML/YAML spec, validated (factors fixed, grids or per-trial draws; the trial
  layout; each trial's inputs and random streams from the seed and its index alone);
- :mod:`.trials`: one chunk of trials, hover recovery on the batch kernels or flights on
  ``SimVehicle`` (what a Dask worker runs);
- :mod:`.results`: the results folder, one Parquet file per chunk written atomically, resume;
- :mod:`.runner`: the chunks on a Dask cluster (local processes by default, or ``--scheduler``);
- :mod:`.report`: the survival envelope against the theory, r against r*, failure clusters.
"""
