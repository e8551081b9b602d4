"""File formats, kept apart from the pipeline stages: COLMAP models and databases
(:mod:`.colmap`), kapture (:mod:`.kapture`), hloc query lists and ground truth (:mod:`.queries`)."""
