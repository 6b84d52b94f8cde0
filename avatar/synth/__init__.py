"""Synthetic people for training and evaluation: clothed Anny bodies (:mod:`.people`), Anny
heads with expressions and skin detail (:mod:`.heads`), and the render and colour helpers both
share (:mod:`.common`). Used by ``scripts/`` and tests, never by the build stages."""
