"""Figure 2 of the paper, per query: the global descriptor and its prior frames, covisibility places, 2D-3D matching, PnP; the localizer that composes them and the governor that holds its budget."""
