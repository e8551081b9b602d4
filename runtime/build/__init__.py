"""Every map builder and its executors: from a COLMAP model, known poses, a bag, structure from motion; update, merge and prune of a map."""
