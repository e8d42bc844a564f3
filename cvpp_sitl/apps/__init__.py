"""The tools built on the vehicle: headless flight, Monte Carlo, benchmarks.

Owns: :mod:`.flight` (``fly``: a mission flown as fast as possible, with tracking figures),
:mod:`.montecarlo` (experiment 2 on the batch kernels), :mod:`.campaign` (sweeps of many
trials on Dask, Parquet results, reports), :mod:`.bench` (every speed and latency
figure side by side) and :mod:`.process` (a ``cvpp-sitl run`` subprocess on a free port).

May import: every layer below (``model`` ... ``logs``). Must not import: ``cli``, ``testing``;
holds no physics of its own.
"""
