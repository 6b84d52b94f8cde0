"""The face model and its networks: the linear head model and its MediaPipe correspondence
(:mod:`.model`), the parameters shared by regressor, fit and fusion (:mod:`.params`), the
regressor (:mod:`.regressor`) and the detail displacement (:mod:`.detail`). The face *stage*
that runs them is :mod:`avatar.stages.face`."""
