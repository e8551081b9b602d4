"""A camera stream: tracking between relocalizations, its motion model and guided matching, and replay (a recorded sequence through the localizer) with the outputs its poses go to."""
