"""dtpipe: factory scans to digital twins.

The engine (this package) knows pipelines, artefacts, caches and records; the algorithms live in
`dtpipe.stages`, one module per stage. Importing `dtpipe` is cheap: heavy libraries (open3d, torch,
pxr) are imported by the stages that need them, when they run.
"""

__version__ = "0.1.0"
