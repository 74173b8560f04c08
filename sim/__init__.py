"""The simulator: a PyBullet world in which a UR10 pushes jointed cylinders, the scene
families of the paper, and the data-set format.

Modules: `scenes` (scene values and families), `pushes` (push-path samplers, including
the paper's sparse trajectory), `arm` (the UR10 URDF from its DH table), `world`
(`World(WorldConfig).reset(scene)`, `.execute_push(path_xy, speed) -> Recording`),
`dataset` (on-disk format, `load`), `generate` (seeded, resumable, parallel generation),
`show` (PNG/GIF rendering), `cli` (`brdpn-sim`).
"""
