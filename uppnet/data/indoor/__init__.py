"""The indoor world: procedural flats, offices and studios, a handheld depth camera, and pairs in
the conventions of ScanNet (one frame against the scene's reconstruction) and 3DMatch / 3DLoMatch
(fused fragments by overlap).

Modules: ``styles`` (styles and layouts), ``plan`` (floor plans), ``furniture`` and ``furnish``
(what stands in the rooms), ``world`` (the mesh and the walkable floor), ``camera`` (the depth
camera), ``handheld`` (trajectories), ``scenes`` (scenes on disk in ScanNet's exported layout,
splits), ``unbalanced`` (ScanNet-style pairs), ``fragments`` (3DMatch-style fragments and pairs),
``cli`` (``uppnet-data indoor ...``).
"""
