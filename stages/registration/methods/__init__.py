"""The register stage's methods, each `register(Registration) -> {scan index: pose (4, 4)}`:
`tls` (global registration of every pair and a pose graph), `icp` (refine the given poses) and
`kiss` (kiss-icp over sequential frames). stages/register.py picks one by name."""
