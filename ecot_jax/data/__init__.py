"""Demonstration data: reasoning records (schema), annotation (annotate), generation (generate),
the on-disk dataset store (store), RLDS/TFDS import and export (convert) and the batch loader
(loader). Submodules are imported explicitly; importing this package loads nothing heavy."""
