"""Semantic TSDF fusion and chunked 3D maps of the knee (the paper's "3D semantic mapping"),
after the networks in the `inference` layer (`docs/conventions.md`): depth, labels and camera
poses from any source fused into Open3D voxel blocks with per-voxel class evidence, one
labelled map per chunk of frames.

Modules, one job each: `types` (the dataclasses that flow between the inference stages),
`volume` (the semantic TSDF), `chunks` (chunking and skipped frames), `sources` (where depth,
labels and poses come from), `ply` (our labelled PLY files), `evaluate` (map scores against
the true surface), `render` (pictures of a map), `plots` (the trajectory figure), `offline`
(`arthromap fuse`) and `cli`. Nothing is imported here, so that the command line stays light.
"""
