"""The published dataset: visibility, splits, statistics, export in the EMDB format and its reader."""
