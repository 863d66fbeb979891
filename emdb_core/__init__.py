"""emdb_core: math and I/O of the EMDB capture pipeline (no Dagster here).

Layers, lowest first: geometry/, body/, io/, render/ -> sensors/, sync/, calibration/ ->
fitting/, evaluation/, release/. synthetic/ (the capture simulator) sits beside the pipeline.
"""

__version__ = "0.1.0"
