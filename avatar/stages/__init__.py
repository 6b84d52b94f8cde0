"""The stages of ``avatar build``, one module each, in the order the pipeline runs them.

``io`` (load the photo) -> ``detect`` (MediaPipe) -> ``plan`` (what runs, and why not) ->
``fit`` (the body model fitted to the person) -> ``face`` (regressor, landmark fit, detail,
placement) -> ``bodynet`` (the clothed surface from the body network) -> ``fuse`` (the face
into the surface) -> ``texture`` -> ``export`` (GLB/OBJ/PLY bytes) -> ``verify`` (renders and
checks). Each stage is a pure function from typed, frozen records to a typed, frozen record
(:mod:`avatar.records`); :mod:`avatar.pipeline` wires them. Stages never import
:mod:`avatar.synth` or :mod:`avatar.eval` (``tests/test_architecture.py`` checks it).
"""
