"""Evaluation: the THuman/CAPE (ICON) and NoW metrics (:mod:`.metrics`) and the glTF
validator (:mod:`.gltf`). Used by ``scripts/`` and tests, never by the build stages."""
