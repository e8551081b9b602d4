"""File formats, kept apart from the pipeline stages: COLMAP models and databases
(:mod:`.colmap`), kapture (:mod:`.kapture`), hloc query lists and ground truth (:mod:`.queries`),
TUM trajectories (:mod:`.tum`), the service's schema-1 pose records (:mod:`.poses`)."""
