# Register the scans of a site and write the merged cloud and every scanner's pose; no meshing.
#   dtpipe run pipelines/register-only.yaml --input 'site/*.e57' --output site/registered
name: register-only
description: Merged, registered cloud (PLY) and the station poses (JSON, and FrameTransforms in run.mcap).
inputs: [scans/*]            # replace with your scans, or pass --input
units: m
output: out
stages:
  - type: ingest
  - type: register
  - type: export             # given only a cloud, export writes registered_cloud.ply and registered_poses.json
    name: registered
