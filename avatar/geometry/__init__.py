"""Geometry primitives shared by the stages, the fits, the generators and the evaluation.

Each primitive is written once: mesh measures and normals (:mod:`.mesh`), rasterisation and
barycentric coordinates (:mod:`.raster`), closest points on a mesh (:mod:`.closest`),
subdivision (:mod:`.subdivide`), the camera and the coordinate frames (:mod:`.camera`,
:mod:`.frames`), implicit-surface extraction on grids (:mod:`.grid`) and image sampling
(:mod:`.sampling`). Nothing here imports a stage.
"""
