"""The evaluation layer: conventional PID baselines, comparison reports and Monte Carlo studies.

Heavy optional dependencies (pandas, matplotlib, dask) are imported by the submodules on use.
"""
