"""Programs around the localizer: the demo, the device calibration, the map view, the synthetic scenes."""
